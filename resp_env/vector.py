"""The vectorised API: ``n_envs`` environments stepped as one batch, with auto-reset in one place (gymnax/JaxMARL
style), and a thin numpy wrapper for training loops outside JAX.

Functional (pure, jit-able; all arrays have a leading ``B = n_envs`` axis, then ``N`` agent slots)::

    venv = VectorEnv(scenario, params, n_envs=1024)
    vstate, obs = venv.reset(jax.random.PRNGKey(0))               # obs (B, N, D)
    vstate, obs, rewards, terminated, truncated, info = venv.step(vstate, actions)   # actions (B, N) or (B, N, 2)

``VectorState`` carries the batched ``EnvState`` and each environment's key stream, so ``step`` takes no key:
environment b's first episode uses the episode key ``jax.random.split(key, n_envs)[b]`` and the step keys of
``resp_env.rollout.step_key_stream`` (it replays ``rollout(key, ...)`` and the PettingZoo env reset with
``options={"key": ...}``); later episodes use keys split off a per-environment carry.

Auto-reset happens only in ``VectorEnv.step``: where an environment's episode ends (``info.done``: time limit, or
no agent left and no arrivals), the returned state and ``obs`` are those of its next episode (same step, "same-step"
autoreset); the last observation of the ended episode is ``info.final_obs``. ``rewards``, ``terminated`` and
``truncated`` (``(B, N)``, per slot, as ``resp_env.env.step``) always belong to the step just taken.
``info.active (B, N)`` marks the slots holding an agent after the step (after the reset where one happened).
The restart runs under a batch-level ``lax.cond``: steps where no episode ends skip it.

Spaces (``observation_space``, ``action_space``, and ``single_*`` for one environment) are gymnasium ``Box``es
with the finite bounds of ``resp_env.observation``. ``NumpyVectorEnv`` wraps the same calls with numpy in and out
(``reset(seed)``, ``step(actions)``), one compiled call and one device -> host copy per step.
"""

from __future__ import annotations

import functools

import equinox as eqx
import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from resp_env.env import reset as env_reset
from resp_env.env import step as env_step
from resp_env.env_host import action_size
from resp_env.env_types import EnvParams, EnvState, StepInfo
from resp_env.observation import OBS_OWN, observation_bounds, observation_size
from resp_env.rollout import step_key_stream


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


class VectorEnv(eqx.Module):
    """``n_envs`` copies of the env on ``scenario`` (static: hashable, usable as a jit static argument)."""

    scenario: object = eqx.field(static=True)
    params: EnvParams = eqx.field(static=True)
    n_envs: int = eqx.field(static=True)

    def __check_init__(self):
        if self.n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {self.n_envs}")

    # ----- spaces -----------------------------------------------------------------------------------------------
    @property
    def single_observation_space(self) -> gymnasium.spaces.Box:
        """One environment: ``Box (N, D)`` float32."""
        low, high = observation_bounds(self.params)
        n = self.params.max_agents
        return gymnasium.spaces.Box(np.tile(low, (n, 1)), np.tile(high, (n, 1)), dtype=np.float32)

    @property
    def single_action_space(self) -> gymnasium.spaces.Box:
        """One environment: ``Box (N,)`` of gammas (``responsibility``) or ``Box (N, 2)`` of accelerations."""
        n = self.params.max_agents
        if self.params.action_mode == "responsibility":
            lo, hi = self.params.gamma_action_range
            return gymnasium.spaces.Box(lo, hi, (n,), np.float32)
        u = self.params.filter.u_max
        return gymnasium.spaces.Box(-u, u, (n, 2), np.float32)

    @property
    def observation_space(self) -> gymnasium.spaces.Box:
        return _batched(self.single_observation_space, self.n_envs)

    @property
    def action_space(self) -> gymnasium.spaces.Box:
        return _batched(self.single_action_space, self.n_envs)

    # ----- reset / step -----------------------------------------------------------------------------------------
    def reset(self, key: jax.Array) -> tuple[VectorState, Float[Array, "B N D"]]:
        """Start every environment: episode keys ``split(key, n_envs)``; returns the state and ``obs (B, N, D)``."""
        episode_keys = jax.random.split(key, self.n_envs)
        state, obs, stream = jax.vmap(lambda k: _start(k, self.params, self.scenario))(episode_keys)
        carry = jax.vmap(lambda k: jax.random.fold_in(k, 2))(episode_keys)  # distinct from the step stream (1)
        return VectorState(env=state, stream=stream, carry=carry), obs

    def step(self, vstate: VectorState, actions: Array):
        """Step every environment with ``actions`` (``(B, N)``/``(B, N, 1)`` gammas or ``(B, N, 2)``
        accelerations; entries of empty slots are ignored) and reset those whose episode ended.

        Returns ``(vstate, obs (B, N, D), rewards (B, N), terminated (B, N), truncated (B, N), VectorInfo)``."""
        params = self.params
        actions = jnp.reshape(actions, (self.n_envs, params.max_agents, action_size(params)))
        actions = actions[..., 0] if actions.shape[-1] == 1 else actions

        def one(state, stream, act):
            key = jax.random.split(jax.random.fold_in(stream, state.time))[1]
            return env_step(key, state, act, params)

        nxt, obs, rewards, terminated, truncated, info = jax.vmap(one)(vstate.env, vstate.stream, actions)
        done = info.episode_done

        def restart(operands):
            """The one place where episodes restart: the next episode's start where this one ended."""
            nxt, stream, carry, obs = operands
            new_carry, episode_key = jax.vmap(jax.random.split, out_axes=1)(carry)
            fresh, fresh_obs, fresh_stream = jax.vmap(lambda k: _start(k, params, self.scenario))(episode_key)

            def pick(a, b):
                return jnp.where(jnp.reshape(done, done.shape + (1,) * (a.ndim - 1)), a, b)

            return (jax.tree_util.tree_map(pick, fresh, nxt), pick(fresh_stream, stream), pick(new_carry, carry),
                    pick(fresh_obs, obs))

        # Skipped (not just masked) on the many steps where no episode ends.
        state, stream, carry, obs_out = jax.lax.cond(
            jnp.any(done), restart, lambda operands: operands, (nxt, vstate.stream, vstate.carry, obs)
        )
        final_obs = obs
        obs = obs_out
        vinfo = VectorInfo(step=info, done=done, final_obs=final_obs, active=state.present)
        return VectorState(env=state, stream=stream, carry=carry), obs, rewards, terminated, truncated, vinfo


def _batched(space: gymnasium.spaces.Box, n_envs: int) -> gymnasium.spaces.Box:
    return gymnasium.spaces.Box(
        np.broadcast_to(space.low, (n_envs, *space.shape)), np.broadcast_to(space.high, (n_envs, *space.shape)),
        dtype=space.dtype,
    )


@functools.cache
def compiled_vector(venv: VectorEnv):
    """``(reset(key), step(vstate, actions))`` of ``venv`` jitted; cached, so equal configurations share code."""
    return jax.jit(venv.reset), jax.jit(venv.step)


@functools.cache
def _compiled_numpy_step(venv: VectorEnv):
    def step_and_pack(vstate, actions):
        vstate, obs, rewards, terminated, truncated, info = venv.step(vstate, actions)
        f = jnp.float32
        packed = jnp.concatenate(
            [obs, info.final_obs, rewards[..., None], terminated[..., None].astype(f),
             truncated[..., None].astype(f), info.active[..., None].astype(f),
             jnp.broadcast_to(info.done[:, None, None], rewards.shape + (1,)).astype(f),
             info.step.collided[..., None].astype(f), info.step.arrived[..., None].astype(f),
             info.step.gamma[..., None].astype(f), info.step.u_safe.astype(f)],
            axis=-1,
        )
        return vstate, packed

    return jax.jit(step_and_pack)


class NumpyVectorEnv:
    """Numpy in, numpy out over ``VectorEnv`` (gymnasium-vector style, same-step autoreset).

    ``reset(seed) -> (obs (B, N, D), infos)``; ``step(actions) -> (obs, rewards (B, N), terminated (B, N),
    truncated (B, N), infos)`` with ``infos = {"done" (B,), "final_obs" (B, N, D), "active" (B, N),
    "collided" (B, N), "arrived" (B, N), "gamma" (B, N), "u_safe" (B, N, 2)}``.
    """

    metadata = {"autoreset_mode": "same-step"}

    def __init__(self, scenario, params: EnvParams | None = None, n_envs: int = 16):
        if params is None:
            params = scenario.default_params() if hasattr(scenario, "default_params") else EnvParams()
        self.venv = VectorEnv(scenario=scenario, params=params, n_envs=n_envs)
        self.num_envs = n_envs
        self.single_observation_space = self.venv.single_observation_space
        self.single_action_space = self.venv.single_action_space
        self.observation_space = self.venv.observation_space
        self.action_space = self.venv.action_space
        self._reset, _ = compiled_vector(self.venv)
        self._step = _compiled_numpy_step(self.venv)
        self._obs_dim = observation_size(params)
        self.state: VectorState | None = None

    def reset(self, seed: int | None = None, options: dict | None = None):
        if options:
            raise ValueError(f"NumpyVectorEnv.reset takes no options, got {sorted(options)}")
        seed = int(np.random.SeedSequence().entropy % (2**31)) if seed is None else int(seed)
        self.action_space.seed(seed)
        self.state, obs = self._reset(jax.random.PRNGKey(seed))
        obs = np.asarray(obs)
        return obs, {"active": obs[..., OBS_OWN - 1] > 0.5}

    def step(self, actions):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, np.float32)
        if not np.isfinite(actions).all():
            raise ValueError("non-finite actions")
        self.state, packed = self._step(self.state, actions)
        host = np.asarray(packed)
        d = self._obs_dim
        obs, final_obs = host[..., :d], host[..., d: 2 * d]
        rest = host[..., 2 * d:]
        infos = {
            "done": rest[:, 0, 4] > 0.5, "final_obs": final_obs, "active": rest[..., 3] > 0.5,
            "collided": rest[..., 5] > 0.5, "arrived": rest[..., 6] > 0.5, "gamma": rest[..., 7],
            "u_safe": rest[..., 8:10],
        }
        return obs, rest[..., 0], rest[..., 1] > 0.5, rest[..., 2] > 0.5, infos

    def close(self):
        self.state = None
