"""Batched rollouts of the simulator with ``jax.lax.scan`` over time and ``jax.vmap`` over environments.

Used to make synthetic datasets with ground-truth gamma (sampled gammas are recorded) and by closed-loop
simulation. Rollouts do not auto-reset: run ``n_steps <= params.horizon`` for one episode per environment (after
the time limit every remaining agent reports ``truncated`` and no new agent arrives).

A policy is a pure function ``policy(key, obs (N, D), state: EnvState, params) -> actions`` for one environment
(``(N,)`` gammas or ``(N, 2)`` accelerations, by ``params.action_mode``); it is vmapped with the step.
"""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from resp_env.env import ScenarioLike, desired_controls, reset, step
from resp_env.env_types import EnvParams, EnvState

Policy = Callable[[jax.Array, Array, EnvState, EnvParams], Array]


def sampled_gamma_policy(key: jax.Array, obs: Array, state: EnvState, params: EnvParams) -> Array:
    """``responsibility`` mode: every agent acts with the gamma drawn by the sampler (ground-truth data)."""
    return state.gamma


def desired_control_policy(key: jax.Array, obs: Array, state: EnvState, params: EnvParams) -> Array:
    """``control`` mode: every agent requests its desired policy's control (filtered with the sampled gamma)."""
    return desired_controls(state, params)


def default_policy(params: EnvParams) -> Policy:
    """The policy that reproduces the env's own behaviour in ``params.action_mode``."""
    return sampled_gamma_policy if params.action_mode == "responsibility" else desired_control_policy


class Trajectory(eqx.Module):
    """A batch of rollouts, time-major: ``T`` steps, ``B`` environments, ``N`` slots.

    - ``states (T+1, B, N, 4)``, ``present (T+1, B, N)``, ``agent_id (T+1, B, N)``, ``radii (T+1, B, N)``,
      ``route (T+1, B, N, W, 2)``: the state before each step and after the last one (index 0 = reset).
    - ``u_des, u_safe (T, B, N, 2)``, ``gamma (T, B, N)``, ``slack (T, B)``, ``min_distance (T, B)``: the filter's
      inputs and outputs at each step (``StepInfo``).
    - ``rewards (T, B, N)``, ``terminated, truncated, collided, arrived, acted (T, B, N)``, ``episode_done (T, B)``.
    - ``final_states (T, B, N, 4)``: positions after each step including agents that terminated in it (the
      next ``states`` entry has already freed their slots).
    """

    states: Float[Array, "T1 B N 4"]
    present: Bool[Array, "T1 B N"]
    agent_id: Int[Array, "T1 B N"]
    radii: Float[Array, "T1 B N"]
    route: Float[Array, "T1 B N W 2"]
    u_des: Float[Array, "T B N 2"]
    u_safe: Float[Array, "T B N 2"]
    gamma: Float[Array, "T B N"]
    slack: Float[Array, "T B"]
    min_distance: Float[Array, "T B"]
    rewards: Float[Array, "T B N"]
    terminated: Bool[Array, "T B N"]
    truncated: Bool[Array, "T B N"]
    collided: Bool[Array, "T B N"]
    arrived: Bool[Array, "T B N"]
    acted: Bool[Array, "T B N"]
    episode_done: Bool[Array, "T B"]
    final_states: Float[Array, "T B N 4"]

    @property
    def n_steps(self) -> int:
        return self.u_safe.shape[0]

    @property
    def n_envs(self) -> int:
        return self.u_safe.shape[1]


def step_key_stream(episode_key: jax.Array) -> jax.Array:
    """Base of an episode's step keys: step t uses ``fold_in(step_key_stream(k), t)``, split into
    ``(policy key, env key)``. Reset consumes the episode key itself. The PettingZoo wrapper follows the same
    scheme, so an episode replays identically there (``reset(options={"key": k})``)."""
    return jax.random.fold_in(episode_key, 1)


def rollout(
    key: jax.Array,
    params: EnvParams,
    scenario: ScenarioLike,
    policy: Policy | None,
    n_envs: int,
    n_steps: int,
) -> tuple[EnvState, Trajectory]:
    """Roll out ``n_envs`` independent episodes for ``n_steps``; returns ``(final_state, trajectory)``.

    Environment b's episode key is ``jax.random.split(key, n_envs)[b]`` (see ``step_key_stream``), so a given
    key always gives the same batch.
    ``policy=None`` uses ``default_policy(params)``. ``scenario`` may also be one ``Scene`` (shared by all).
    Jit with ``params``, ``scenario``, ``policy``, ``n_envs``, ``n_steps`` static (``rollout_jit``).
    """
    if n_envs < 1 or n_steps < 1:
        raise ValueError(f"n_envs and n_steps must be >= 1, got {n_envs}, {n_steps}")
    policy = default_policy(params) if policy is None else policy
    env_keys = jax.random.split(key, n_envs)
    state, obs = jax.vmap(lambda k: reset(k, params, scenario))(env_keys)
    stream = jax.vmap(step_key_stream)(env_keys)

    def one_env_step(k, s, o):
        k_policy, k_step = jax.random.split(k)
        actions = policy(k_policy, o, s, params)
        return step(k_step, s, actions, params)

    batched_step = jax.vmap(one_env_step)

    def body(carry, t):
        s, o = carry
        keys_t = jax.vmap(lambda k: jax.random.fold_in(k, t))(stream)
        record = (s.states, s.present, s.agent_id, s.radii, s.route)
        s_next, o_next, rewards, terminated, truncated, info = batched_step(keys_t, s, o)
        out = record + (
            info.u_des, info.u_safe, info.gamma, info.slack, info.min_distance, rewards, terminated, truncated,
            info.collided, info.arrived, info.acted, info.episode_done,
            _positions_after(s, info, s_next),
        )
        return (s_next, o_next), out

    (final, _), out = jax.lax.scan(body, (state, obs), jnp.arange(n_steps))
    (states, present, agent_id, radii, route, u_des, u_safe, gamma, slack, min_distance, rewards, terminated,
     truncated, collided, arrived, acted, episode_done, final_states) = out

    def append(history, last):
        return jnp.concatenate([history, last[None]], axis=0)

    trajectory = Trajectory(
        states=append(states, final.states),
        present=append(present, final.present),
        agent_id=append(agent_id, final.agent_id),
        radii=append(radii, final.radii),
        route=append(route, final.route),
        u_des=u_des,
        u_safe=u_safe,
        gamma=gamma,
        slack=slack,
        min_distance=min_distance,
        rewards=rewards,
        terminated=terminated,
        truncated=truncated,
        collided=collided,
        arrived=arrived,
        acted=acted,
        episode_done=episode_done,
        final_states=final_states,
    )
    return final, trajectory


def _positions_after(before: EnvState, info, after: EnvState) -> Array:
    """States right after the move: the next state's rows for slots that acted (spawned slots keep the old)."""
    return jnp.where(info.acted[..., None], after.states, before.states)


rollout_jit = jax.jit(rollout, static_argnames=("params", "scenario", "policy", "n_envs", "n_steps"))
"""``rollout`` compiled once per (params, scenario, policy, n_envs, n_steps)."""
