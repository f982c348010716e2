"""The single-agent view, functional: one controlled agent (the ego) among a population acting through the filter.

``EgoCore`` holds the configuration (scenario, ``EnvParams``, which agent is the ego, the population's policy, the
action scale); ``start`` and ``step`` are pure functions of ONE environment (vmap them for a batch:
``wrappers.vector.EgoVectorEnv``; ``wrappers.gymnasium_env.RespGymEnv`` jits them for one), so the Gymnasium env
and its vector env share every line of the episode's logic.

- The ego: with ``ego_slot = k`` the agent in slot k at reset; with ``ego_slot=None`` (or when slot k is empty
  at reset) the first arrival, the present agent with the smallest id. A scene that starts empty is stepped to
  its first arrival (``wrappers.host.advance_to_arrival``).
- Every other agent acts with ``population`` (a ``resp_env.rollout.StatefulPolicy`` whose carry travels in
  ``EgoState``; ``None``: the env's own behaviour, the gamma sampled from the scene's law), with the policy key
  of ``resp_env.rollout.step_keys``, so the PettingZoo env whose other agents are left out of the actions dict
  steps the same episode.
- The horizon is the state's ``time_limit`` (set by ``start``), so the host faces compile one ``EgoCore`` per
  configuration with ``params.horizon = wrappers.host.COMPILED_HORIZON`` (``compiled``) for every ``max_cycles``.
- The ego's outputs are its slot's: observation row, reward (the shared one with ``RewardWeights.shared``),
  ``terminated`` (it arrived, or collided with ``terminate_on_collision``), ``truncated`` (the time limit, or
  the env's episode ended while the ego was still in it).
- ``whole_episode=True`` (``None``, the default: on when the reward is priority-weighted, the priority task's team
  reward): the ego's episode is the env's. It
  goes on after the ego has left (its observation row is then zeros and its action is ignored), every step's
  reward is the team's (0 when no agent is present), and it ends only with the env's episode (``truncated`` at the
  time limit, ``terminated`` when nothing more can happen). So the return is the team's over the same window
  whatever the ego does: an ego cannot raise it by staying longer or leaving sooner.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Int

from resp_env.env_types import EnvParams, EnvState
from resp_env.observation import observation_size
from resp_env.spaces import action_size
from resp_env.types import Scene
from wrappers.host import (
    HostLayout,
    acted_step,
    compiled_params,
    population_init,
    reset_fields,
    start_episode,
    step_fields,
)

EGO_SCALARS = ("ego_slot",)


class EgoState(eqx.Module):
    """One environment of the single-agent view: the core's ``env`` state, the episode's step-key ``stream``,
    the population's ``carry`` and the ego's agent id ``ego_id ()``."""

    env: EnvState
    stream: jax.Array
    carry: Any
    ego_id: Int[Array, ""]


def ego_layout(params: EnvParams, extra_obs: tuple[str, ...] = (), extra_scalars: tuple[str, ...] = ()) -> HostLayout:
    """The host record of the ego: one row (its slot's fields) and the scalars, plus ``ego_slot``."""
    return HostLayout(observation_size(params), extra_obs, EGO_SCALARS + extra_scalars)


def _ego_rows(rows: dict, slot: Array) -> dict:
    return {name: jnp.asarray(value)[slot][None] for name, value in rows.items()}


class EgoCore(eqx.Module):
    """Configuration of the single-agent view (module docstring); ``population`` may hold arrays (a trained
    model), the rest is static."""

    scenario: object = eqx.field(static=True)
    params: EnvParams = eqx.field(static=True)
    population: Any = None
    ego_slot: int | None = eqx.field(static=True, default=None)
    action_scale: str = eqx.field(static=True, default="normalised")
    whole_episode: bool | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.ego_slot is not None and not 0 <= self.ego_slot < self.params.max_agents:
            raise ValueError(f"ego_slot {self.ego_slot} outside the {self.params.max_agents} slots")
        mode = getattr(self.population, "action_mode", None)
        if mode is not None and mode != self.params.action_mode:
            raise ValueError(f"the population acts in {mode!r} mode; the env's action_mode is {self.params.action_mode!r}")

    def compiled(self) -> "EgoCore":
        """This configuration as the host faces compile it: every horizon alike (``wrappers.host.compiled_params``;
        pass the horizon to ``start``)."""
        return dataclasses.replace(self, params=compiled_params(self.params))

    @property
    def follows_episode(self) -> bool:
        """The ego's episode is the env's (``whole_episode``, module docstring)."""
        return self.params.rewards.priority_weighted if self.whole_episode is None else self.whole_episode

    @property
    def fast_forward(self) -> bool:
        return self.params.arrivals is not None

    def choose_ego(self, state: EnvState) -> Int[Array, ""]:
        """Slot of the ego at reset (module docstring)."""
        big = jnp.iinfo(jnp.int32).max
        first = jnp.argmin(jnp.where(state.present, state.agent_id, big))
        if self.ego_slot is None:
            return first
        return jnp.where(state.present[self.ego_slot], self.ego_slot, first)

    def start(self, key: jax.Array, scene: Scene | None = None,
              time_limit: Array | int | None = None) -> tuple[EgoState, dict, dict]:
        """``(state, rows, scalars)`` at the start of the episode of episode key ``key``: the ego's record fields
        (one row). ``time_limit``: the episode's horizon (``None``: ``params.horizon``; ``wrappers.host``)."""
        env, stream, obs = start_episode(key, self.params, self.scenario, self.fast_forward, scene, time_limit)
        slot = self.choose_ego(env)
        rows, scalars = reset_fields(env, obs)
        scalars["ego_slot"] = slot
        state = EgoState(env=env, stream=stream, carry=population_init(self.population, env, self.params),
                         ego_id=env.agent_id[slot])
        return state, _ego_rows(rows, slot), scalars

    def ego_slot_of(self, state: EgoState) -> tuple[Int[Array, ""], Bool[Array, ""]]:
        """``(slot, present)`` of the ego in ``state`` (slot 0 when it is gone)."""
        here = state.env.present & (state.env.agent_id == state.ego_id)
        return jnp.argmax(here), jnp.any(here)

    def step(self, state: EgoState, action: Array) -> tuple[EgoState, dict, dict, Bool[Array, ""]]:
        """The ego acts with ``action (action_size,)`` (on ``action_scale``), the others with the population:
        ``(state, rows, scalars, done)``; ``done`` = the ego's episode ended (terminated or truncated)."""
        params = self.params
        n, width = params.max_agents, action_size(params)
        slot, here = self.ego_slot_of(state)
        given = (jnp.arange(n) == slot) & here
        values = jnp.broadcast_to(jnp.reshape(jnp.asarray(action, jnp.float32), (width,)), (n, width))
        nxt, carry, obs, rewards, terminated, truncated, info = acted_step(
            state.stream, state.env, state.carry, values, given, params, self.action_scale, self.population
        )
        episode_done = info.episode_done | (nxt.time >= nxt.time_limit)
        rows, scalars = step_fields(obs, rewards, terminated, truncated, info, nxt.present, nxt.time, episode_done)
        if self.follows_episode:
            ego_truncated = nxt.time >= nxt.time_limit
            ego_terminated = episode_done & ~ego_truncated
            team = jnp.max(jnp.where(info.acted, rewards, -jnp.inf), initial=-jnp.inf)
            rows = _ego_rows(rows, slot)
            rows["reward"] = jnp.where(jnp.any(info.acted), team, 0.0)[None]
            rows["obs"] = jnp.where(here, rows["obs"], 0.0)  # gone: slot 0 would show another agent's row
        else:
            ego_terminated = terminated[slot] & here
            ego_truncated = (truncated[slot] & here) | (episode_done & ~ego_terminated)
            rows = _ego_rows(rows, slot)
        rows["terminated"], rows["truncated"] = ego_terminated[None], ego_truncated[None]
        scalars["ego_slot"] = slot
        done = ego_terminated | ego_truncated
        return EgoState(env=nxt, stream=state.stream, carry=carry, ego_id=state.ego_id), rows, scalars, done
