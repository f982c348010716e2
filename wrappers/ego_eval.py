"""Episode returns in one compiled program: many seeded episodes of the single-agent view (``ego_returns``: an
``EgoCore``, the ego acting with a function of its observation, the others with the core's population) or of
the whole team (``team_returns``: every agent acting with one policy, the PettingZoo env's episodes).

This is how the priority task is scored without a host loop (``bench/reward_incentive.py``,
``examples/ppo_jax.py``): ``lax.scan`` over the steps of one episode, ``vmap`` over the episode keys. An
episode's return is the sum of the ego's rewards until its episode ends (terminated or truncated), the return
the Gymnasium id reports for the same seed.
"""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from resp_env.rollout import rollout_episodes_jit
from wrappers.ego import EgoCore
from wrappers.host import episode_keys_of_seeds

Act = Callable[[Float[Array, "D"], jax.Array], Float[Array, "A"]]
"""``act(obs (D,), key) -> action (A,)`` on the core's action scale (a policy's deterministic or sampled action)."""


@eqx.filter_jit
def ego_returns(core: EgoCore, act: Act, keys: jax.Array, n_steps: int) -> dict[str, Float[Array, "B"]]:
    """Per episode of the episode keys ``keys (B, ...)``, at most ``n_steps`` steps each (the horizon is
    ``n_steps``): ``return`` (the ego's rewards until its episode ended), ``length`` (its steps), ``contact_steps``
    (steps after which some pair of agents overlapped) and ``fallback_steps`` (steps the filter fell back)."""

    def one(key):
        state, rows, _ = core.start(key, None, n_steps)

        def body(carry, t):
            state, obs, totals, done = carry
            action = act(obs, jax.random.fold_in(key, t))
            nxt, rows, scalars, ended = core.step(state, action)
            live = (~done).astype(jnp.float32)
            step = {"return": rows["reward"][0], "length": 1.0, "contact_steps": scalars["min_distance"] < 0,
                    "fallback_steps": scalars["filter_fallback"]}
            totals = {name: totals[name] + live * jnp.asarray(value, jnp.float32) for name, value in step.items()}
            return (nxt, rows["obs"][0], totals, done | ended), None

        zeros = {name: jnp.zeros(()) for name in ("return", "length", "contact_steps", "fallback_steps")}
        (_, _, totals, _), _ = jax.lax.scan(body, (state, rows["obs"][0], zeros, jnp.zeros((), bool)),
                                            jnp.arange(n_steps))
        return totals

    return jax.vmap(one)(keys)


class ConstantAct(eqx.Module):
    """``act(obs, key) -> value``: the same action every step (an array, so every constant shares one program)."""

    value: Float[Array, "A"]

    def __call__(self, obs: Float[Array, "D"], key: jax.Array | None = None) -> Float[Array, "A"]:
        return self.value


class ConstantGammaPolicy(eqx.Module):
    """A core policy: every agent at ``gamma`` (an array: one compiled rollout for every constant)."""

    gamma: Float[Array, ""]
    action_mode = "responsibility"
    filter_params = None
    desired = None  # any desired policy: the env's

    def init(self, state, params, recorded=None) -> tuple:
        return ()

    def __call__(self, key, state, carry, params):
        return jnp.full(state.present.shape, self.gamma, state.states.dtype), carry


def team_returns(params, scenario, policy, keys: jax.Array, n_steps: int) -> np.ndarray:
    """``(B,)`` the team's return of each episode of ``keys`` (every agent acting with ``policy``, a core policy):
    the shared reward of each step (0 when nobody is present) summed over ``n_steps``. With a shared reward this
    is the return of ``ego_returns`` on a core whose episode is the env's (``EgoCore.whole_episode``) when the
    ego acts like the others."""
    _, traj = rollout_episodes_jit(keys, params, scenario, policy, n_steps)
    rewards, acted = np.asarray(traj.rewards), np.asarray(traj.acted)
    per_step = np.where(acted.any(-1), np.max(np.where(acted, rewards, -np.inf), -1), 0.0)
    return per_step.sum(0)


T_975 = {19: 2.093, 31: 2.040, 63: 1.998, 127: 1.979, 255: 1.969}
"""Two-sided 95% t quantiles by degrees of freedom (others from scipy)."""


def paired_interval(diff) -> dict[str, float]:
    """``{"mean", "ci_low", "ci_high"}``: the mean of paired differences ``diff (B,)`` and its 95% t-interval."""
    diff = np.asarray(diff, np.float64)
    df = len(diff) - 1
    if df < 1:
        raise ValueError("a paired interval needs at least 2 episodes")
    if df in T_975:
        t = T_975[df]
    else:
        from scipy import stats

        t = float(stats.t.ppf(0.975, df))
    half = t * diff.std(ddof=1) / np.sqrt(len(diff))
    return {"mean": float(diff.mean()), "ci_low": float(diff.mean() - half), "ci_high": float(diff.mean() + half)}


def seeded_keys(seeds) -> jax.Array:
    """The episode keys of Gymnasium seeds (``reset(seed=s)`` of the registered ids plays episode ``s``)."""
    return episode_keys_of_seeds(seeds)[1]
