"""The host record: how every host-side face (PettingZoo, Gymnasium, numpy/gymnasium vector envs) gets one step's
outputs off the device, and the compiled single-environment calls of the PettingZoo and Gymnasium envs.

Each compiled call derives its keys (``resp_env.rollout.step_keys``, the one step-key rule: a host episode
replays the rollout of the same episode key), fills in the actions of the agents not controlled from the host
(their ``population`` policy: the env's sampled gamma by default), and packs every output into ONE float32 array
laid out by a ``HostLayout``, so a step costs one dispatch and one device -> host copy. ``HostLayout.unpack``
gives the ``HostRecord`` (numpy views by field name); ``agent_info`` / ``vector_infos`` build the info of one
agent / of a batch from it, with the same keys on every face (``INFO_KEYS``).

Packed layout (``(..., R + 1, C)``, R rows of per-slot fields, the last row holds the scalars): ``SLOT_FIELDS``
(the observation first), then the layout's extra observation blocks (``obs_arrived``: the arrivals'
observation after a fast-forward; ``final_obs``: the last observation of an episode that the vector env reset),
and ``SCALAR_FIELDS`` plus the layout's extra scalars. Ids are exact in float32 (they stay far below 2**24).

``fast_forward`` (dynamic rosters): when a step leaves no agent in the scene while the arrival process can still
bring one before the horizon, the call keeps stepping the (empty) scene until an agent arrives or the time is up,
so an episode never ends while arrivals are due. The agents that acted report the first step's outputs;
arrivals report the last step's (their observation in ``obs_arrived``).
"""

from __future__ import annotations

import dataclasses
import functools
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from resp_env.env import pairwise_clearance, reset, step
from resp_env.env_types import EnvParams, EnvState, StepInfo
from resp_env.observation import observation_size
from resp_env.rollout import step_key_stream, step_keys
from resp_env.spaces import action_size, env_actions
from resp_env.types import Scene
from resp_env.rollout import default_policy

# (name, width); width None = the observation size D.
SLOT_FIELDS = (
    ("obs", None), ("reward", 1), ("terminated", 1), ("truncated", 1), ("acted", 1), ("spawned", 1),
    ("acted_id", 1), ("spawned_id", 1), ("collided", 1), ("arrived", 1), ("gamma", 1), ("u_des", 2),
    ("u_safe", 2), ("present", 1),
)
SCALAR_FIELDS = ("slack", "min_distance", "episode_done", "time", "filter_ok", "filter_resolved", "filter_fallback",
                 "arrivals_held", "filter_pruned_violation")
INFO_KEYS = (
    "u_des", "u_safe", "gamma", "slack", "min_distance", "collision", "arrived", "active", "slot", "agent_id",
    "agent_terminated", "agent_truncated", "filter_ok", "filter_resolved", "filter_fallback", "arrivals_held",
    "filter_pruned_violation",
)
"""The info keys of one agent, the same on every face (``agent_info``; ``vector_infos`` adds a batch axis)."""


@dataclasses.dataclass(frozen=True)
class HostLayout:
    """Column layout of the packed host array: ``SLOT_FIELDS`` + ``extra_obs`` blocks per row, ``SCALAR_FIELDS`` +
    ``extra_scalars`` in the last row."""

    obs_size: int
    extra_obs: tuple[str, ...] = ()
    extra_scalars: tuple[str, ...] = ()

    @functools.cached_property
    def columns(self) -> dict[str, slice]:
        spans, start = {}, 0
        for name, width in (*SLOT_FIELDS, *((n, None) for n in self.extra_obs)):
            width = self.obs_size if width is None else width
            spans[name] = slice(start, start + width)
            start += width
        return spans

    @functools.cached_property
    def scalars(self) -> tuple[str, ...]:
        return SCALAR_FIELDS + self.extra_scalars

    @property
    def width(self) -> int:
        return max(s.stop for s in self.columns.values())

    def pack(self, rows: dict[str, Array], scalars: dict[str, Array]) -> Float[Array, "R1 C"]:
        """``rows[name] (R,)`` or ``(R, w)`` for every column field, ``scalars[name] ()`` -> ``(R + 1, C)``
        float32 (one environment; vmap it for a batch)."""
        f = jnp.float32
        parts = []
        for name, span in self.columns.items():
            value = jnp.asarray(rows[name]).astype(f)
            parts.append(jnp.reshape(value, (value.shape[0], span.stop - span.start)))
        body = jnp.concatenate(parts, axis=-1)
        values = jnp.stack([jnp.asarray(scalars[name]).astype(f) for name in self.scalars])
        if values.shape[0] > body.shape[1]:
            raise ValueError(f"{values.shape[0]} scalars do not fit a row of {body.shape[1]} columns")
        last = jnp.zeros((body.shape[1],), f).at[: values.shape[0]].set(values)
        return jnp.concatenate([body, last[None]], axis=0)

    def unpack(self, host: np.ndarray) -> HostRecord:
        return HostRecord(self, np.asarray(host))


class HostRecord:
    """Named numpy views of one packed host array (``(..., R + 1, C)``): ``record["gamma"]`` is ``(..., R)``,
    ``record["u_safe"]`` ``(..., R, 2)``, ``record["slack"]`` ``(...)``; flags are floats (> 0.5 is True)."""

    def __init__(self, layout: HostLayout, host: np.ndarray):
        self.layout = layout
        self.host = host
        self._infos: tuple[dict, dict] | None = None

    def info_fields(self) -> tuple[dict, dict]:
        """``(per_row, shared)`` for ``agent_info``, converted once per record (a 6-agent step builds six infos;
        converting each field per agent cost about 30 us an agent): per-row lists / arrays by info key and the
        scene-wide Python scalars."""
        if self._infos is None:
            per_row = {"u_des": self["u_des"], "u_safe": self["u_safe"], "gamma": self["gamma"].tolist(),
                       "collision": (self["collided"] > 0.5).tolist(), "arrived": (self["arrived"] > 0.5).tolist()}
            shared = {"slack": float(self["slack"]), "min_distance": float(self["min_distance"]),
                      "filter_ok": bool(self["filter_ok"] > 0.5), "filter_resolved": bool(self["filter_resolved"] > 0.5),
                      "filter_fallback": bool(self["filter_fallback"] > 0.5),
                      "arrivals_held": int(round(float(self["arrivals_held"]))),
                      "filter_pruned_violation": bool(self["filter_pruned_violation"] > 0.5)}
            self._infos = (per_row, shared)
        return self._infos

    def __getitem__(self, name: str) -> np.ndarray:
        span = self.layout.columns.get(name)
        if span is None:
            return self.host[..., -1, self.layout.scalars.index(name)]
        value = self.host[..., :-1, span]
        is_block = name == "obs" or name in self.layout.extra_obs
        return value if is_block or span.stop - span.start > 1 else value[..., 0]

    def flag(self, name: str) -> np.ndarray:
        return self[name] > 0.5


def agent_info(record: HostRecord, row: int, slot: int, agent_id: int, active: bool, agent_terminated: bool,
               agent_truncated: bool) -> dict:
    """The info of the agent whose outputs are in ``row`` of ``record`` (one environment), keys ``INFO_KEYS``."""
    per_row, shared = record.info_fields()
    return {
        "u_des": per_row["u_des"][row].copy(),
        "u_safe": per_row["u_safe"][row].copy(),
        "gamma": per_row["gamma"][row],
        "slack": shared["slack"],
        "min_distance": shared["min_distance"],
        "collision": per_row["collision"][row],
        "arrived": per_row["arrived"][row],
        "active": bool(active),
        "slot": int(slot),
        "agent_id": int(agent_id),
        "agent_terminated": bool(agent_terminated),
        "agent_truncated": bool(agent_truncated),
        "filter_ok": shared["filter_ok"],
        "filter_resolved": shared["filter_resolved"],
        "filter_fallback": shared["filter_fallback"],
        "arrivals_held": shared["arrivals_held"],
        "filter_pruned_violation": shared["filter_pruned_violation"],
    }


def vector_infos(record: HostRecord, slot: np.ndarray, agent_id: np.ndarray, active: np.ndarray,
                 agent_terminated: np.ndarray, agent_truncated: np.ndarray) -> dict:
    """``agent_info`` for a batch: the same keys, each with the record's leading axes (``(B,)`` scalars, ``(B, R)``
    per-row fields)."""
    return {
        "u_des": record["u_des"], "u_safe": record["u_safe"], "gamma": record["gamma"], "slack": record["slack"],
        "min_distance": record["min_distance"], "collision": record.flag("collided"),
        "arrived": record.flag("arrived"), "active": active, "slot": slot, "agent_id": agent_id,
        "agent_terminated": agent_terminated, "agent_truncated": agent_truncated,
        "filter_ok": record.flag("filter_ok"), "filter_resolved": record.flag("filter_resolved"),
        "filter_fallback": record.flag("filter_fallback"),
        "arrivals_held": np.rint(record["arrivals_held"]).astype(np.int64),
        "filter_pruned_violation": record.flag("filter_pruned_violation"),
    }


# ----- fields of one step ----------------------------------------------------------------------------------------
def step_fields(obs, rewards, terminated, truncated, info: StepInfo, present, time, episode_done) -> tuple[dict, dict]:
    """``(rows, scalars)`` of a core step: the host record's fields (``present`` and ``time`` after the step)."""
    rows = dict(
        obs=obs, reward=rewards, terminated=terminated, truncated=truncated, acted=info.acted, spawned=info.spawned,
        acted_id=jnp.where(info.acted, info.agent_id, -1), spawned_id=jnp.where(info.spawned, info.agent_id, -1),
        collided=info.collided, arrived=info.arrived, gamma=info.gamma, u_des=info.u_des, u_safe=info.u_safe,
        present=present,
    )
    scalars = dict(slack=info.slack, min_distance=info.min_distance, episode_done=episode_done, time=time,
                   filter_ok=info.filter_ok, filter_resolved=info.filter_resolved,
                   filter_fallback=info.filter_fallback, arrivals_held=info.arrivals_held,
                   filter_pruned_violation=info.filter_pruned_violation)
    return rows, scalars


def reset_fields(state: EnvState, obs) -> tuple[dict, dict]:
    """``(rows, scalars)`` at reset: rewards and flags 0, ``spawned`` = present, the sampled gamma."""
    n = state.present.shape[0]
    zeros_n = jnp.zeros(n, bool)
    zeros2 = jnp.zeros((n, 2), jnp.float32)
    min_distance, _ = pairwise_clearance(state.states, state.radii, state.present)
    rows = dict(
        obs=obs, reward=jnp.zeros(n), terminated=zeros_n, truncated=zeros_n, acted=zeros_n, spawned=state.present,
        acted_id=jnp.full(n, -1), spawned_id=jnp.where(state.present, state.agent_id, -1), collided=zeros_n,
        arrived=zeros_n, gamma=state.gamma, u_des=zeros2, u_safe=zeros2, present=state.present,
    )
    scalars = dict(slack=jnp.zeros(()), min_distance=min_distance, episode_done=jnp.zeros((), bool), time=state.time,
                   filter_ok=jnp.ones((), bool), filter_resolved=jnp.zeros((), bool),
                   filter_fallback=jnp.zeros((), bool), arrivals_held=jnp.zeros((), jnp.int32),
                   filter_pruned_violation=jnp.zeros((), bool))
    return rows, scalars


def advance_to_arrival(stream, state, obs, spawned, spawned_id, params: EnvParams):
    """Step an empty scene (no agent present) until an agent arrives or the horizon is reached; returns the state
    and the observation, ``spawned`` mask and ids of the step that brought the arrivals (inputs if none ran).

    The empty steps run without the filter: with no agent present the step's state and observation do not depend
    on it (every control is masked to 0), and leaving it out keeps the filter out of the episode-start program,
    which then compiles in a fraction of the time (the step program holds the filter once)."""
    params = dataclasses.replace(params, use_filter=False)
    idle = jnp.zeros((params.max_agents, action_size(params)), state.states.dtype)
    idle = idle[:, 0] if idle.shape[1] == 1 else idle

    def empty_but_arrivals_due(carry):
        s = carry[0]
        return ~jnp.any(s.present) & (s.time < s.time_limit)

    def advance(carry):
        s = carry[0]
        s, o, _, _, _, i = step(step_keys(stream, s.time)[1], s, idle, params)
        return s, o, i.spawned, jnp.where(i.spawned, i.agent_id, -1)

    return jax.lax.while_loop(empty_but_arrivals_due, advance, (state, obs, spawned, spawned_id))


# ----- the population: who acts for the agents the host does not control -----------------------------------------
def population_actions(population, key, state: EnvState, carry, params: EnvParams):
    """``(actions (N, A), carry)`` of ``population`` (a ``resp_env.rollout.StatefulPolicy``; ``None``: the env's
    own behaviour, ``resp_env.rollout.default_policy``) for every slot."""
    if population is None:
        actions = default_policy(params)(key, None, state, params)
    else:
        actions, carry = population(key, state, carry, params)
    return jnp.reshape(actions, (params.max_agents, action_size(params))), carry


def population_init(population, state: EnvState, params: EnvParams):
    return () if population is None else population.init(state, params)


def acted_step(stream, state: EnvState, carry, values, given, params: EnvParams, action_scale: str, population):
    """One core step where slots with ``given (N,)`` act with ``values (N, A)`` (on ``action_scale``) and the others
    with ``population``: ``(next state, carry, obs, rewards, terminated, truncated, StepInfo)``."""
    policy_key, env_key = step_keys(stream, state.time)
    default, carry = population_actions(population, policy_key, state, carry, params)
    actions = jnp.where(given[:, None], env_actions(values, params, action_scale).astype(default.dtype), default)
    actions = actions[:, 0] if actions.shape[1] == 1 else actions
    nxt, obs, rewards, terminated, truncated, info = step(env_key, state, actions, params)
    return nxt, carry, obs, rewards, terminated, truncated, info


def start_episode(key: jax.Array, params: EnvParams, scenario, fast_forward: bool, scene: Scene | None = None,
                  time_limit: Array | int | None = None):
    """``(state, stream, obs)`` of the episode with episode key ``key`` (``scenario(key)``, or ``scene``); with
    ``fast_forward`` an empty initial scene is stepped to its first arrival (or the time limit). ``time_limit``: the
    episode's horizon (``EnvState.time_limit``; ``None``: ``params.horizon``), a traced value (``compiled_params``)."""
    state, obs = reset(key, params, scene if scene is not None else scenario)
    if time_limit is not None:
        state = dataclasses.replace(state, time_limit=jnp.asarray(time_limit, jnp.int32))
    stream = step_key_stream(key)
    if fast_forward:
        state, obs, _, _ = advance_to_arrival(stream, state, obs, state.present, state.agent_id, params)
    return state, stream, obs


# ----- one program for every horizon, and a line while it compiles ---------------------------------------------
COMPILED_HORIZON = 1
"""The ``EnvParams.horizon`` of every compiled host call (``compiled_params``). The horizon a face runs with travels
as a value (``EnvState.time_limit``, set by ``start_episode``), so a new ``max_cycles`` reuses the compiled code;
no compiled host path reads ``params.horizon`` (were one to, its episodes would end after one step, which the
tests would see)."""


def compiled_params(params: EnvParams) -> EnvParams:
    """``params`` with ``horizon = COMPILED_HORIZON``: the configuration the host faces compile and cache by."""
    return dataclasses.replace(params, horizon=COMPILED_HORIZON)


def time_limit_of(params: EnvParams) -> np.ndarray:
    """``params.horizon`` as the int32 value the compiled calls take (one dtype, so one compiled program)."""
    return np.asarray(params.horizon, np.int32)


def announce_compile(compiled, what: str) -> None:
    """One line on stderr before the first call of the jitted ``compiled`` (``what``: e.g. ``"intersection step"``),
    which traces and compiles it (or loads it from JAX's persistent cache): a first call can take many seconds
    and would otherwise print nothing."""
    if compiled._cache_size() == 0:
        print(f"resp: compiling {what} (first call only, cached afterwards)...", file=sys.stderr, flush=True)


# ----- the PettingZoo env's compiled calls ---------------------------------------------------------------------
def pettingzoo_layout(params: EnvParams, fast_forward: bool) -> HostLayout:
    return HostLayout(observation_size(params), ("obs_arrived",) if fast_forward else ())


def step_packed(stream, state: EnvState, values: Float[Array, "N A"], given: Bool[Array, "N"], params: EnvParams,
                fast_forward: bool, action_scale: str) -> tuple[EnvState, Float[Array, "R1 C"]]:
    """One PettingZoo step: slots with ``given`` act with ``values`` (``(N, action_size)``), the others with the
    env's default policy; returns the next state and the packed record (``pettingzoo_layout``)."""
    nxt, _, obs, rewards, terminated, truncated, info = acted_step(stream, state, (), values, given, params,
                                                                   action_scale, None)
    rows, scalars = step_fields(obs, rewards, terminated, truncated, info, nxt.present, nxt.time, info.episode_done)
    if fast_forward:
        nxt, rows["obs_arrived"], rows["spawned"], rows["spawned_id"] = advance_to_arrival(
            stream, nxt, obs, info.spawned, rows["spawned_id"], params
        )
        rows["present"], scalars["time"] = nxt.present, nxt.time
    scalars["episode_done"] = info.episode_done | (nxt.time >= nxt.time_limit)
    return nxt, pettingzoo_layout(params, fast_forward).pack(rows, scalars)


def reset_packed(key: jax.Array, params: EnvParams, scenario, fast_forward: bool, scene: Scene | None = None,
                 time_limit: Array | int | None = None):
    """``(state, stream, packed)`` at the start of the episode of episode key ``key`` (``start_episode``)."""
    state, stream, obs = start_episode(key, params, scenario, fast_forward, scene, time_limit)
    rows, scalars = reset_fields(state, obs)
    if fast_forward:
        rows["obs_arrived"] = obs
    return state, stream, pettingzoo_layout(params, fast_forward).pack(rows, scalars)


def next_episode_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(carried key, this episode's key)`` = ``split(key)``: successive resets without a seed."""
    carried, episode_key = jax.random.split(key)
    return carried, episode_key


next_episode_key_jit = jax.jit(next_episode_key)


@jax.jit
def _episode_keys_of_seeds(seeds):
    return jax.vmap(lambda s: next_episode_key(jax.random.PRNGKey(s)))(seeds)


def episode_keys_of_seeds(seeds) -> tuple[jax.Array, jax.Array]:
    """``(carried keys, episode keys)`` for ``seeds`` (``(B,)`` ints): ``next_episode_key(PRNGKey(seed))``, the
    key every face derives from ``reset(seed=...)``, so a seed gives the same episode in each of them."""
    return _episode_keys_of_seeds(jnp.asarray(np.asarray(seeds, np.uint32)))


def fresh_seed() -> int:
    """A seed from the OS entropy (reset without a seed)."""
    return int(np.random.SeedSequence().entropy % (2**31))


def reset_keys(carried: jax.Array | None, seed: int | None, options: dict) -> tuple[jax.Array, jax.Array]:
    """``(carried key, episode key)`` of a host face's ``reset``: the one seed -> key -> episode rule. ``seed``
    restarts the face's key at ``PRNGKey(seed)``; without one the carried key goes on (the first reset draws a
    seed from the OS); every reset splits the episode's key off it (``next_episode_key``), and ``options["key"]``
    replaces that episode key (the carried key still advances)."""
    if seed is not None:
        carried = jax.random.PRNGKey(seed)
    elif carried is None:
        carried = jax.random.PRNGKey(fresh_seed())
    carried, episode_key = next_episode_key_jit(carried)
    if options.get("key") is not None:
        episode_key = jnp.asarray(options["key"])
    return carried, episode_key


def cache_key(population: Any):
    """A hashable stand-in for ``population`` (a policy holding arrays is keyed by identity)."""
    try:
        hash(population)
        return population
    except TypeError:
        return ("id", id(population))


def compiled_step(params: EnvParams, fast_forward: bool, state_treedef, action_scale: str = "normalised"):
    """``step_packed`` jitted for one configuration, every horizon alike (``compiled_params``; the horizon is the
    state's ``time_limit``), on the state's leaves (``_compiled_step``)."""
    return _compiled_step(compiled_params(params), fast_forward, state_treedef, action_scale)


@functools.cache
def _compiled_step(params: EnvParams, fast_forward: bool, state_treedef, action_scale: str = "normalised"):
    """``step_packed`` jitted for one configuration, on the state's leaves:
    ``f(stream, leaves, values, given) -> (leaves, packed)`` with ``leaves`` the tuple of
    ``jax.tree_util.tree_flatten(state)`` for ``state_treedef``.

    Cached by configuration, so every env with equal parameters shares one compiled step. The configuration is
    bound here rather than passed as a static argument (that hashed the parameter tree on every call), and the
    state travels as a flat tuple, which jax flattens in C++ (an Equinox module is flattened in Python); the costs
    avoided: docs/measured.md."""

    def run(stream, leaves, values, given):
        state = jax.tree_util.tree_unflatten(state_treedef, leaves)
        nxt, packed = step_packed(stream, state, values, given, params, fast_forward, action_scale)
        return tuple(jax.tree_util.tree_leaves(nxt)), packed

    return jax.jit(run)


def compiled_reset(params: EnvParams, scenario, fast_forward: bool):
    """``reset_packed`` jitted for one configuration, every horizon alike (``compiled_params``):
    ``f(key, scene=None, time_limit=time_limit_of(params)) -> (state, stream, packed)``."""
    return _compiled_reset(compiled_params(params), scenario, fast_forward)


@functools.cache
def _compiled_reset(params: EnvParams, scenario, fast_forward: bool):
    return jax.jit(functools.partial(reset_packed, params=params, scenario=scenario, fast_forward=fast_forward))


# ----- reset options -----------------------------------------------------------------------------------------------
RESET_OPTIONS = ("scene", "key")
"""The ``reset(options=...)`` keys of the single-environment faces (PettingZoo and Gymnasium)."""


def checked_reset_options(options: dict | None, accepted=RESET_OPTIONS, ignored=(), what: str = "this env") -> dict:
    """``options`` (``{}`` for ``None``) after refusing keys outside ``accepted`` (``ignored`` keys pass silently),
    and a ``"scene"`` that is not a ``resp_env.types.Scene``."""
    options = options or {}
    unknown = sorted(set(options) - set(accepted) - set(ignored))
    if unknown:
        raise ValueError(f"unknown reset option(s) {unknown}; {what} accepts {list(accepted)}")
    scene = options.get("scene")
    if scene is not None and not isinstance(scene, Scene):
        raise TypeError(f"options['scene'] must be a resp_env.types.Scene, got {type(scene).__name__}")
    return options
