"""Compiled single-environment calls for host-side shells (the PettingZoo wrapper): each is ONE jitted call that
derives its keys, fills in default actions and packs every per-slot output into one float32 array, so a wrapper
step costs one dispatch and one device -> host copy.

Packed layout (``(N + 1, C)`` float32, N slots; the last row holds the scalars): columns ``PACKED`` below, the
observation first. ``agent_id`` is exact in float32 (ids stay far below 2**24). ``reset_packed`` uses the same
layout (rewards and flags 0, ``spawned`` = present at reset).

Keys follow ``resp_env.rollout.step_key_stream``: step t of an episode uses ``split(fold_in(stream, t))[1]``, so a
wrapper episode replays the rollout of the same episode key.

``fast_forward`` (dynamic rosters): when a step leaves no agent in the scene while the arrival process can still
bring one before the horizon, the call keeps stepping the (empty) scene until an agent arrives or the time is up,
so a PettingZoo episode never ends while arrivals are due. The agents that acted report the first step's outputs;
arrivals report the last step's (their observation in ``obs_arrived``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from resp_env.env import pairwise_clearance, reset, step
from resp_env.env_types import EnvParams, EnvState, StepInfo
from resp_env.observation import observation_size
from resp_env.rollout import default_policy, step_key_stream
from resp_env.types import Scene

# Per-slot columns after the observation (D columns), then (fast_forward only) the arrivals' observation.
SLOT_COLUMNS = (
    "reward", "terminated", "truncated", "acted", "spawned", "acted_id", "spawned_id", "collided", "arrived",
    "gamma", "u_des_x", "u_des_y", "u_safe_x", "u_safe_y", "present",
)
SCALAR_COLUMNS = ("slack", "min_distance", "episode_done", "time", "filter_ok", "filter_resolved", "filter_fallback")


def action_size(params: EnvParams) -> int:
    """Per-agent action width: 1 (gamma) in ``responsibility`` mode, 2 (acceleration) in ``control`` mode."""
    return 1 if params.action_mode == "responsibility" else 2


def packed_width(params: EnvParams, fast_forward: bool) -> int:
    d = observation_size(params)
    return d + len(SLOT_COLUMNS) + (d if fast_forward else 0)


def columns(params: EnvParams) -> dict[str, int]:
    """Column index of each per-slot field (``obs`` spans ``[0, D)``, ``obs_arrived`` ``[obs_arrived, +D)``)."""
    d = observation_size(params)
    index = {name: d + i for i, name in enumerate(SLOT_COLUMNS)}
    index["obs_arrived"] = d + len(SLOT_COLUMNS)
    return index


class _Reported(NamedTuple):
    """The per-step fields the host reads (from ``StepInfo`` after a step, zeros at reset)."""

    gamma: Array
    u_des: Array
    u_safe: Array
    collided: Array
    arrived: Array
    slack: Array
    min_distance: Array
    filter_ok: Array
    filter_resolved: Array
    filter_fallback: Array

    @classmethod
    def of(cls, info: StepInfo) -> _Reported:
        return cls(info.gamma, info.u_des, info.u_safe, info.collided, info.arrived, info.slack, info.min_distance,
                   info.filter_ok, info.filter_resolved, info.filter_fallback)


def _pack(obs, rewards, terminated, truncated, acted, spawned, acted_id, spawned_id, info: _Reported, present,
          obs_arrived, episode_done, time, fast_forward: bool):
    f = jnp.float32
    per_slot = [
        obs.astype(f), rewards[:, None].astype(f), terminated[:, None].astype(f), truncated[:, None].astype(f),
        acted[:, None].astype(f), spawned[:, None].astype(f), acted_id[:, None].astype(f),
        spawned_id[:, None].astype(f), info.collided[:, None].astype(f), info.arrived[:, None].astype(f),
        info.gamma[:, None].astype(f), info.u_des.astype(f), info.u_safe.astype(f), present[:, None].astype(f),
    ]
    if fast_forward:
        per_slot.append(obs_arrived.astype(f))
    rows = jnp.concatenate(per_slot, axis=-1)
    scalars = jnp.stack([info.slack.astype(f), info.min_distance.astype(f), episode_done.astype(f), time.astype(f),
                         info.filter_ok.astype(f), info.filter_resolved.astype(f), info.filter_fallback.astype(f)])
    last = jnp.zeros((rows.shape[1],), f).at[: scalars.shape[0]].set(scalars)
    return jnp.concatenate([rows, last[None]], axis=0)


def _step_key(stream: jax.Array, time: Array) -> jax.Array:
    return jax.random.split(jax.random.fold_in(stream, time))[1]


def _advance_to_arrival(stream, state, obs, spawned, spawned_id, params: EnvParams, idle):
    """Step an empty scene (no agent present) until an agent arrives or the horizon is reached; returns the state
    and the observation, ``spawned`` mask and ids of the step that brought the arrivals (inputs if none ran)."""

    def empty_but_arrivals_due(carry):
        s = carry[0]
        return ~jnp.any(s.present) & (s.time < params.horizon)

    def advance(carry):
        s = carry[0]
        s, o, _, _, _, i = step(_step_key(stream, s.time), s, idle, params)
        return s, o, i.spawned, jnp.where(i.spawned, i.agent_id, -1)

    return jax.lax.while_loop(empty_but_arrivals_due, advance, (state, obs, spawned, spawned_id))


def step_packed(
    stream: jax.Array, state: EnvState, values: Float[Array, "N A"], given: Bool[Array, "N"], params: EnvParams,
    fast_forward: bool,
) -> tuple[EnvState, Float[Array, "rows C"]]:
    """One wrapper step: slots with ``given`` act with ``values`` (``(N, action_size)``), the others with the
    env's default policy; returns the next state and the packed outputs (module docstring)."""
    default = jnp.reshape(default_policy(params)(None, None, state, params), values.shape).astype(values.dtype)
    actions = jnp.where(given[:, None], values, default)
    actions = actions[:, 0] if actions.shape[1] == 1 else actions
    nxt, obs, rewards, terminated, truncated, info = step(_step_key(stream, state.time), state, actions, params)
    acted_id = jnp.where(info.acted, info.agent_id, -1)
    spawned, spawned_id, obs_arrived = info.spawned, jnp.where(info.spawned, info.agent_id, -1), obs
    if fast_forward:
        nxt, obs_arrived, spawned, spawned_id = _advance_to_arrival(
            stream, nxt, obs_arrived, spawned, spawned_id, params, jnp.zeros_like(actions)
        )
    episode_done = info.episode_done | (nxt.time >= params.horizon)
    packed = _pack(obs, rewards, terminated, truncated, info.acted, spawned, acted_id, spawned_id,
                   _Reported.of(info), nxt.present, obs_arrived, episode_done, nxt.time, fast_forward)
    return nxt, packed


def reset_packed(
    key: jax.Array, params: EnvParams, scenario, fast_forward: bool, scene: Scene | None = None
) -> tuple[EnvState, jax.Array, Float[Array, "rows C"]]:
    """Start an episode from episode key ``key`` (``scenario(key)``, or ``scene`` when given): the state, the
    step-key stream and the packed outputs (observations, ``spawned`` = present, ``min_distance``). With
    ``fast_forward`` an empty initial scene is stepped to its first arrival (or the horizon)."""
    state, obs = reset(key, params, scene if scene is not None else scenario)
    n = params.max_agents
    stream = step_key_stream(key)
    if fast_forward:  # an empty start with arrivals due begins at the first arrival
        idle = jnp.zeros((n,) if params.action_mode == "responsibility" else (n, 2), state.states.dtype)
        state, obs, _, _ = _advance_to_arrival(stream, state, obs, state.present, state.agent_id, params, idle)
    min_distance, _ = pairwise_clearance(state.states, state.radii, state.present)
    zeros_n = jnp.zeros(n, bool)
    ids = jnp.where(state.present, state.agent_id, -1)
    zeros2 = jnp.zeros((n, 2), jnp.float32)
    info = _Reported(gamma=state.gamma, u_des=zeros2, u_safe=zeros2, collided=zeros_n, arrived=zeros_n,
                     slack=jnp.zeros((), jnp.float32), min_distance=min_distance, filter_ok=jnp.ones((), bool),
                     filter_resolved=jnp.zeros((), bool), filter_fallback=jnp.zeros((), bool))
    packed = _pack(obs, jnp.zeros(n), zeros_n, zeros_n, zeros_n, state.present, jnp.full(n, -1), ids, info,
                   state.present, obs, jnp.zeros((), bool), state.time, fast_forward)
    return state, stream, packed


def next_episode_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(carried key, this episode's key)`` = ``split(key)``: successive resets without a seed."""
    carried, episode_key = jax.random.split(key)
    return carried, episode_key


next_episode_key_jit = jax.jit(next_episode_key)


@functools.cache
def compiled_step(params: EnvParams, fast_forward: bool, state_treedef):
    """``step_packed`` jitted for one configuration, on the state's leaves:
    ``f(stream, leaves, values, given) -> (leaves, packed)`` with ``leaves`` the tuple of
    ``jax.tree_util.tree_flatten(state)`` for ``state_treedef``.

    Cached by configuration, so every env with equal parameters shares one compiled step. The configuration is
    bound here rather than passed as a static argument (that hashed the parameter tree on every call, ~30 us),
    and the state travels as a flat tuple, which jax flattens in C++ (an Equinox module is flattened in Python;
    ~40 us of a 6-agent step)."""

    def run(stream, leaves, values, given):
        state = jax.tree_util.tree_unflatten(state_treedef, leaves)
        nxt, packed = step_packed(stream, state, values, given, params=params, fast_forward=fast_forward)
        return tuple(jax.tree_util.tree_leaves(nxt)), packed

    return jax.jit(run)


@functools.cache
def compiled_reset(params: EnvParams, scenario, fast_forward: bool):
    """``reset_packed`` jitted for one configuration: ``f(key, scene=None) -> (state, stream, packed)``."""
    return jax.jit(functools.partial(reset_packed, params=params, scenario=scenario, fast_forward=fast_forward))
