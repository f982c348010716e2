"""The vectorised API: ``n_envs`` environments stepped as one batch, with auto-reset in one place (gymnax/JaxMARL
style). The host shells over it (numpy in and out, gymnasium ``VectorEnv``) live in ``wrappers.vector``.

Functional (pure, jit-able; all arrays have a leading ``B = n_envs`` axis, then ``N`` agent slots)::

    venv = VectorEnv(scenario, params, n_envs=1024)
    vstate, obs = venv.reset(jax.random.PRNGKey(0))               # obs (B, N, D); or reset_from(episode_keys)
    vstate, obs, rewards, terminated, truncated, info = venv.step(vstate, actions)   # actions (B, N) or (B, N, 2)

``VectorState`` carries the batched ``EnvState`` and each environment's key stream, so ``step`` takes no key:
environment b's first episode uses the episode key ``jax.random.split(key, n_envs)[b]`` and the step keys of
``resp_env.rollout.step_key_stream`` / ``step_keys`` (it replays ``rollout(key, ...)`` and the PettingZoo env reset with
``options={"key": ...}``); later episodes use keys split off a per-environment carry.

Auto-reset happens only in ``VectorEnv.step``: where an environment's episode ends (``info.done``: time limit, or
no agent left and no arrivals), the returned state and ``obs`` are those of its next episode (same step, "same-step"
autoreset); the last observation of the ended episode is ``info.final_obs``. ``rewards``, ``terminated`` and
``truncated`` (``(B, N)``, per slot, as ``resp_env.env.step``) always belong to the step just taken.
``info.active (B, N)`` marks the slots holding an agent after the step (after the reset where one happened).
The restart runs under a batch-level ``lax.cond``: steps where no episode ends skip it.

Actions are on ``action_scale`` (``resp_env.spaces``: ``"normalised"`` ``[-1, 1]`` -> log weight by default, or
``"gamma"``). Spaces (``observation_space``, ``action_space``, and ``single_*`` for one environment) are gymnasium
``Box``es from ``resp_env.spaces``.
"""

from __future__ import annotations

import functools

import equinox as eqx
import gymnasium
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from resp_env.env import reset as env_reset
from resp_env.env import step as env_step
from resp_env.env_types import EnvParams, EnvState, StepInfo
from resp_env.rollout import step_key_stream, step_keys
from resp_env.spaces import action_size, batched, check_action_scale, env_actions
from resp_env.spaces import action_space as make_action_space
from resp_env.spaces import observation_space as make_observation_space


class VectorState(eqx.Module):
    """Batched state: ``env (B, ...)`` (``EnvState``), ``stream (B, key)`` (this episode's step-key stream) and
    ``carry (B, key)`` (the key the next episode's key is split from)."""

    env: EnvState
    stream: jax.Array
    carry: jax.Array


class VectorInfo(eqx.Module):
    """What ``VectorEnv.step`` reports besides ``(obs, rewards, terminated, truncated)``.

    - ``step (StepInfo)``: the core's per-step info of the step just taken, ``(B, ...)``.
    - ``done (B,)``: the episode ended at this step (and the environment was reset).
    - ``final_obs (B, N, D)``: observation after the step, before any reset (= ``obs`` where not ``done``).
    - ``active (B, N)``: slots holding an agent in the returned state.
    """

    step: StepInfo
    done: Bool[Array, "B"]
    final_obs: Float[Array, "B N D"]
    active: Bool[Array, "B N"]


def _start(episode_key: jax.Array, params: EnvParams, scenario):
    state, obs = env_reset(episode_key, params, scenario)
    return state, obs, step_key_stream(episode_key)


def first_carry(episode_keys: jax.Array) -> jax.Array:
    """Each environment's key carry after its first episode key: later episodes' keys are split off it."""
    return jax.vmap(lambda k: jax.random.fold_in(k, 2))(episode_keys)  # distinct from the step stream (1)


class VectorEnv(eqx.Module):
    """``n_envs`` copies of the env on ``scenario`` (static: hashable, usable as a jit static argument)."""

    scenario: object = eqx.field(static=True)
    params: EnvParams = eqx.field(static=True)
    n_envs: int = eqx.field(static=True)
    action_scale: str = eqx.field(static=True, default="normalised")

    def __check_init__(self):
        if self.n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {self.n_envs}")
        check_action_scale(self.action_scale)

    # ----- spaces -----------------------------------------------------------------------------------------------
    @property
    def single_observation_space(self) -> gymnasium.spaces.Box:
        """One environment: ``Box (N, D)`` float32."""
        return make_observation_space(self.params, (self.params.max_agents,))

    @property
    def single_action_space(self) -> gymnasium.spaces.Box:
        """One environment: ``Box (N,)`` (gammas or normalised) or ``Box (N, 2)`` (accelerations)."""
        return make_action_space(self.params, self.action_scale, (self.params.max_agents,))

    @property
    def observation_space(self) -> gymnasium.spaces.Box:
        return batched(self.single_observation_space, self.n_envs)

    @property
    def action_space(self) -> gymnasium.spaces.Box:
        return batched(self.single_action_space, self.n_envs)

    # ----- reset / step -----------------------------------------------------------------------------------------
    def reset(self, key: jax.Array) -> tuple[VectorState, Float[Array, "B N D"]]:
        """Start every environment: episode keys ``split(key, n_envs)``; returns the state and ``obs (B, N, D)``."""
        return self.reset_from(jax.random.split(key, self.n_envs))

    def reset_from(self, episode_keys: jax.Array) -> tuple[VectorState, Float[Array, "B N D"]]:
        """Start environment b from episode key ``episode_keys[b]`` (``(B,)`` keys: per-env seeds)."""
        state, obs, stream = jax.vmap(lambda k: _start(k, self.params, self.scenario))(episode_keys)
        carry = first_carry(episode_keys)
        return VectorState(env=state, stream=stream, carry=carry), obs

    def step(self, vstate: VectorState, actions: Array):
        """Step every environment with ``actions`` on ``action_scale`` (``(B, N)``/``(B, N, 1)`` gammas or
        ``(B, N, 2)`` accelerations; entries of empty slots are ignored) and reset those whose episode ended.

        Returns ``(vstate, obs (B, N, D), rewards (B, N), terminated (B, N), truncated (B, N), VectorInfo)``."""
        params = self.params
        actions = jnp.reshape(actions, (self.n_envs, params.max_agents, action_size(params)))
        actions = env_actions(actions[..., 0] if actions.shape[-1] == 1 else actions, params, self.action_scale)

        def one(state, stream, act):
            return env_step(step_keys(stream, state.time)[1], state, act, params)

        nxt, obs, rewards, terminated, truncated, info = jax.vmap(one)(vstate.env, vstate.stream, actions)
        done = info.episode_done

        start = jax.vmap(lambda k: _start(k, params, self.scenario))
        (state, obs_out, stream), carry = autoreset(done, start, (nxt, obs, vstate.stream), vstate.carry)
        final_obs = obs
        obs = obs_out
        vinfo = VectorInfo(step=info, done=done, final_obs=final_obs, active=state.present)
        return VectorState(env=state, stream=stream, carry=carry), obs, rewards, terminated, truncated, vinfo


def where_done(done: Bool[Array, "B"], fresh, current):
    """Per environment: the leaves of ``fresh`` where ``done``, else those of ``current`` (pytrees, ``(B, ...)``)."""

    def pick(a, b):
        return jnp.where(jnp.reshape(done, done.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree_util.tree_map(pick, fresh, current)


def autoreset(done: Bool[Array, "B"], start, current, carry: jax.Array):
    """THE place where episodes restart: ``(next, carry)`` with ``next`` = ``start(episode_keys)`` where ``done``
    (episode keys split off ``carry (B, key)``, which advances there) and ``current`` elsewhere. ``start`` maps
    ``(B,)`` keys to a pytree shaped like ``current``. Runs under a batch-level ``lax.cond``: skipped, not just
    masked, on the many steps where no episode ends."""

    def restart(operands):
        current, carry = operands
        new_carry, episode_keys = jax.vmap(jax.random.split, out_axes=1)(carry)
        return where_done(done, start(episode_keys), current), where_done(done, new_carry, carry)

    return jax.lax.cond(jnp.any(done), restart, lambda operands: operands, (current, carry))


@functools.cache
def compiled_vector(venv: VectorEnv):
    """``(reset(key), step(vstate, actions))`` of ``venv`` jitted; cached, so equal configurations share code."""
    return jax.jit(venv.reset), jax.jit(venv.step)
