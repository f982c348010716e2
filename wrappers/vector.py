"""Gymnasium vector envs over the JAX core: numpy in, numpy out, one compiled step for all environments.

- ``RespVectorEnv``: every agent of ``n_envs`` environments (``resp_env.vector.VectorEnv``): observations
  ``(B, N, D)``, actions ``(B, N)`` (``(B, N, 2)`` in ``control`` mode), rewards / flags ``(B, N)``.
- ``EgoVectorEnv``: ``n_envs`` copies of the single-agent view (``wrappers.ego.EgoCore`` vmapped; what
  ``gymnasium.make_vec(id, num_envs=n, vectorization_mode="vector_entry_point")`` returns): observations
  ``(B, D)``, actions ``(B, 1)``, rewards / flags ``(B,)``. Environment b runs the episodes of
  ``gymnasium.make(id)`` reset once with seed ``seed + b`` and then reset without a seed, so it is step for step
  ``gymnasium.vector.SyncVectorEnv`` over ``gymnasium.make(id)`` in the same autoreset mode.

Both are ``gymnasium.vector.VectorEnv`` subclasses with ``single_observation_space`` / ``single_action_space`` and
``reset(seed=int | list[int], options=)`` (environment b gets ``seed + b`` for an int, ``seeds[b]`` for a list;
each seed gives the episode key of ``wrappers.host.episode_keys_of_seeds``, as the single-env faces do;
``options={"keys": (B,) episode keys}`` replaces them). Every step is one jitted call and one device -> host copy
(``wrappers.host.HostLayout``). ``infos`` has the keys of the single-env faces (``wrappers.host.INFO_KEYS``) with a
batch axis, plus ``done`` (the episode ended on this step).

Autoreset (``metadata["autoreset_mode"]``, https://farama.org/Vector-Autoreset-Mode):

- ``AutoresetMode.SAME_STEP`` (``RespVectorEnv``; ``EgoVectorEnv``'s default): where an episode ends, the returned
  observation is the next episode's first one and ``infos["final_obs"]`` (with the mask ``infos["_final_obs"]``)
  holds the last one of the ended episode; the other infos are the step's.
- ``AutoresetMode.NEXT_STEP`` (``EgoVectorEnv(..., autoreset_mode=AutoresetMode.NEXT_STEP)``, or through
  ``make_vec(id, num_envs=n, vectorization_mode="vector_entry_point", autoreset_mode="next_step")``: Gymnasium
  1.x refuses ``vector_kwargs`` for a vector entry point and passes keywords to it): a step returns the ended
  episode's last observation; the next step ignores that environment's action and returns the next episode's
  first observation with reward 0, ``terminated = truncated = False`` and the reset's infos, as
  ``gymnasium.vector.SyncVectorEnv`` does. Gymnasium's ``NormalizeObservation`` needs this mode.

Subprocess vector envs and SuperSuit: XLA's runtime threads do not survive ``fork``; a child forked from a
process that has started JAX deadlocks in its first JAX call. ``check_fork_safe`` (``wrappers.multiprocess``)
turns that into a clear error; use ``context="spawn"`` / ``"forkserver"`` (``gymnasium.vector.AsyncVectorEnv``)
or one process with these vector envs (one compiled step already runs every environment).
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.vector import AutoresetMode

from resp_env.env_types import EnvParams
from resp_env.observation import observation_size
from resp_env.spaces import batched, check_action_scale
from resp_env.spaces import action_space as make_action_space
from resp_env.spaces import observation_space as make_observation_space
from resp_env.vector import VectorEnv, autoreset, first_carry
from scenarios.base import require_scenario
from wrappers.ego import EgoCore, ego_layout
from wrappers.host import (
    HostLayout,
    announce_compile,
    cache_key,
    checked_reset_options,
    episode_keys_of_seeds,
    fresh_seed,
    time_limit_of,
    reset_fields,
    step_fields,
    vector_infos,
)
from wrappers.multiprocess import check_fork_safe
from wrappers.population import LAW, load_population

VECTOR_SCALARS = ("done",)
RESET_OPTIONS = ("keys",)


def _seeds(seed, n_envs: int) -> list[int]:
    if seed is None:
        seed = fresh_seed()
    if isinstance(seed, (int, np.integer)):
        return [int(seed) + b for b in range(n_envs)]
    seeds = [int(s) for s in seed]
    if len(seeds) != n_envs:
        raise ValueError(f"{len(seeds)} seeds for {n_envs} environments")
    return seeds


class _HostVectorEnv(gymnasium.vector.VectorEnv):
    """Shared host side: seeding, options and the one-copy unpacking."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def _episode_keys(self, seed, options) -> jax.Array:
        check_fork_safe()
        options = checked_reset_options(options, accepted=RESET_OPTIONS, what="this vector env")
        seeds = _seeds(seed, self.num_envs)
        self._np_random_seed = seeds[0]
        self.action_space.seed(seeds[0])
        if options.get("keys") is not None:
            keys = jnp.asarray(options["keys"])
            if keys.shape[0] != self.num_envs:
                raise ValueError(f"options['keys'] has {keys.shape[0]} keys for {self.num_envs} environments")
            return keys
        return episode_keys_of_seeds(seeds)[1]

    def _check_actions(self, actions) -> np.ndarray:
        check_fork_safe()
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        actions = np.asarray(actions, np.float32)
        if not np.isfinite(actions).all():
            raise ValueError("non-finite actions")
        return actions

    def close_extras(self, **kwargs):
        self._state = None


class RespVectorEnv(_HostVectorEnv):
    """Every agent of ``n_envs`` environments of ``scenario`` (module docstring)."""

    def __init__(self, scenario, params: EnvParams | None = None, n_envs: int = 16, action_scale: str = "normalised"):
        check_fork_safe("RespVectorEnv")
        scenario = require_scenario(scenario, "RespVectorEnv")
        if params is None:
            params = scenario.default_params()
        self.venv = VectorEnv(scenario=scenario, params=params, n_envs=n_envs, action_scale=action_scale)
        self.params = params
        self.num_envs = n_envs
        self.single_observation_space = self.venv.single_observation_space
        self.single_action_space = self.venv.single_action_space
        self.observation_space = self.venv.observation_space
        self.action_space = self.venv.action_space
        self._layout = HostLayout(observation_size(params), ("final_obs",), VECTOR_SCALARS)
        self._reset, self._step = _compiled_vector(self.venv, self._layout)
        self._state = None

    def reset(self, *, seed=None, options: dict | None = None):
        self._state, packed = self._reset(self._episode_keys(seed, options))
        rec = self._layout.unpack(np.asarray(packed))
        return rec["obs"], self._infos(rec, rec["spawned_id"])

    def _infos(self, rec, agent_id) -> dict:
        present = rec.flag("present")
        slot = np.broadcast_to(np.arange(self.params.max_agents), present.shape)
        infos = vector_infos(rec, slot, agent_id.astype(np.int64), present, rec.flag("terminated"),
                             rec.flag("truncated"))
        done = rec.flag("done")
        infos.update(final_obs=rec["final_obs"], _final_obs=done, done=done)
        return infos

    def step(self, actions):
        actions = self._check_actions(actions)
        self._state, packed = self._step(self._state, actions)
        rec = self._layout.unpack(np.asarray(packed))
        infos = self._infos(rec, np.where(rec.flag("acted"), rec["acted_id"], rec["spawned_id"]))
        return rec["obs"], rec["reward"], rec.flag("terminated"), rec.flag("truncated"), infos


_VECTOR: dict = {}


def _compiled_vector(venv: VectorEnv, layout: HostLayout):
    """``(reset(episode_keys), step(vstate, actions) -> (vstate, packed (B, N + 1, C)))`` of ``venv``, jitted."""
    if venv in _VECTOR:
        return _VECTOR[venv]

    def step(vstate, actions):
        vstate, obs, rewards, terminated, truncated, info = venv.step(vstate, actions)
        step_info = info.step

        def pack(obs, final_obs, rewards, terminated, truncated, step_info, active, done, time):
            rows, scalars = step_fields(obs, rewards, terminated, truncated, step_info, active, time, done)
            rows["final_obs"] = final_obs
            scalars["done"] = done
            return layout.pack(rows, scalars)

        packed = jax.vmap(pack)(obs, info.final_obs, rewards, terminated, truncated, step_info, info.active,
                                info.done, vstate.env.time)
        return vstate, packed

    def reset(episode_keys):
        vstate, obs = venv.reset_from(episode_keys)

        def pack(state, obs):
            rows, scalars = reset_fields(state, obs)
            rows["final_obs"] = obs
            scalars["done"] = jnp.zeros((), bool)
            return layout.pack(rows, scalars)

        return vstate, jax.vmap(pack)(vstate.env, obs)

    _VECTOR[venv] = (jax.jit(reset), jax.jit(step))
    return _VECTOR[venv]


AUTORESET_MODES = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)


def checked_autoreset_mode(mode) -> AutoresetMode:
    """``mode`` as an ``AutoresetMode``: the enum, its value (``"NextStep"``, ``"SameStep"``) or its name in any case
    (``"next_step"``, ``"SAME_STEP"``); only the two modes the ego vector env implements are accepted."""
    if isinstance(mode, AutoresetMode):
        chosen = mode
    else:
        spelled = {m.value.lower(): m for m in AutoresetMode} | {m.name.lower(): m for m in AutoresetMode}
        chosen = spelled.get(str(mode).lower())
    if chosen not in AUTORESET_MODES:
        names = ", ".join(f"AutoresetMode.{m.name}" for m in AUTORESET_MODES)
        raise ValueError(f"unknown or unsupported autoreset_mode {mode!r}; choose {names}")
    return chosen


class EgoVectorEnv(_HostVectorEnv):
    """``n_envs`` copies of the single-agent view (module docstring; keywords as ``RespGymEnv``), with
    ``autoreset_mode`` ``AutoresetMode.SAME_STEP`` (default) or ``AutoresetMode.NEXT_STEP`` (module docstring)."""

    def __init__(self, scenario, params: EnvParams | None = None, n_envs: int = 16, ego_slot: int | None = None,
                 others: Any = LAW, action_scale: str = "normalised", autoreset_mode=AutoresetMode.SAME_STEP):
        check_fork_safe("EgoVectorEnv")
        scenario = require_scenario(scenario, "EgoVectorEnv")
        if params is None:
            params = scenario.default_params()
        check_action_scale(action_scale)
        self.autoreset_mode = checked_autoreset_mode(autoreset_mode)
        self.metadata = dict(self.metadata, autoreset_mode=self.autoreset_mode)
        self.params = params
        self.num_envs = n_envs
        self.core = EgoCore(scenario=scenario, params=params, population=load_population(others, params),
                            ego_slot=ego_slot, action_scale=action_scale)
        self.single_observation_space = make_observation_space(params)
        self.single_action_space = make_action_space(params, action_scale)
        self.observation_space = batched(self.single_observation_space, n_envs)
        self.action_space = batched(self.single_action_space, n_envs)
        same_step = self.autoreset_mode == AutoresetMode.SAME_STEP
        self._layout = ego_layout(params, ("final_obs",) if same_step else (), VECTOR_SCALARS)
        self._reset, self._step = _compiled_ego_vector(self.core.compiled(), self._layout, self.autoreset_mode)
        self._name = scenario.name
        self._state = None
        self._pending = np.zeros(n_envs, bool)  # NEXT_STEP: environments whose episode ended on the last step

    def reset(self, *, seed=None, options: dict | None = None):
        if seed is None:
            seed = fresh_seed()
        keys = self._episode_keys(seed, options)
        if (options or {}).get("keys") is not None:
            carry = first_carry(keys)
        else:  # the key RespGymEnv carries after reset(seed): later episodes are those of its unseeded resets
            carry = episode_keys_of_seeds(_seeds(seed, self.num_envs))[0]
        announce_compile(self._reset, f"{self._name} vector reset")
        self._state, packed = self._reset(keys, carry, time_limit_of(self.params))
        self._pending = np.zeros(self.num_envs, bool)
        rec = self._layout.unpack(np.asarray(packed))
        return rec["obs"][:, 0], self._infos(rec, rec["spawned_id"][:, 0], np.zeros(self.num_envs, bool))

    def _infos(self, rec, agent_id, done) -> dict:
        infos = vector_infos(rec, rec["ego_slot"].astype(np.int64), agent_id.astype(np.int64),
                             rec.flag("present")[:, 0], rec.flag("terminated")[:, 0], rec.flag("truncated")[:, 0])
        for name in ("u_des", "u_safe", "gamma", "collision", "arrived"):
            infos[name] = infos[name][:, 0]
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            infos.update(final_obs=rec["final_obs"][:, 0], _final_obs=done)
        infos["done"] = done
        return infos

    def step(self, actions):
        actions = self._check_actions(actions).reshape(self.action_space.shape)
        announce_compile(self._step, f"{self._name} vector step")
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            self._state, packed = self._step(self._state, actions)
        else:
            self._state, packed = self._step(self._state, actions, self._pending)
        rec = self._layout.unpack(np.asarray(packed))
        done = rec.flag("done")
        acted = rec.flag("acted")[:, 0]
        # NEXT_STEP: an environment reset on this step reports its reset (reward 0, flags False, the new ego's id)
        restarted = self._pending if self.autoreset_mode == AutoresetMode.NEXT_STEP else np.zeros_like(done)
        infos = self._infos(rec, np.where(restarted, rec["spawned_id"][:, 0], rec["acted_id"][:, 0]), done)
        infos["active"] = np.where(restarted, rec.flag("present")[:, 0], acted)
        rewarded = (acted | self.core.follows_episode) & ~restarted  # the team reward goes on after the ego left
        reward = np.where(rewarded, rec["reward"][:, 0], 0.0).astype(np.float32)
        terminated, truncated = rec.flag("terminated")[:, 0], rec.flag("truncated")[:, 0]
        self._pending = done.copy()
        return rec["obs"][:, 0], reward, terminated, truncated, infos


_EGO_VECTOR: dict = {}


def _compiled_ego_vector(core: EgoCore, layout: HostLayout, mode: AutoresetMode):
    """``(reset(episode_keys, carry), step)`` of ``core`` vmapped over environments, each returning
    ``(state, packed (B, 2, C))``; jitted, cached. ``SAME_STEP``: ``step(state, actions)`` restarts the environments
    whose episode ends in that step (``resp_env.vector.autoreset``); ``NEXT_STEP``: ``step(state, actions, pending)``
    restarts, instead of stepping, the environments whose episode ended on the previous step (``pending (B,)``)."""
    key = (cache_key(core), layout, mode)
    if key in _EGO_VECTOR:
        return _EGO_VECTOR[key]

    start_batch = jax.vmap(core.start)
    same_step = mode == AutoresetMode.SAME_STEP

    def start_packed(episode_keys, time_limits):
        state, rows, scalars = start_batch(episode_keys, None, time_limits)
        if same_step:
            rows["final_obs"] = rows["obs"]
        scalars["done"] = jnp.zeros(episode_keys.shape[0], bool)
        return state, jax.vmap(layout.pack)(rows, scalars)

    def reset(episode_keys, carry, time_limit):
        state, packed = start_packed(episode_keys, jnp.broadcast_to(time_limit, episode_keys.shape[:1]))
        return (state, carry), packed

    def step_same(vstate, actions):
        state, carry = vstate
        nxt, rows, scalars, done = jax.vmap(core.step)(state, actions)
        final_obs = rows["obs"]
        restart_batch = functools.partial(start_batch, scene=None, time_limit=state.env.time_limit)
        (nxt, fresh_rows, fresh_scalars), carry = _restart(done, restart_batch, nxt, rows, scalars, carry)
        fresh_rows["final_obs"] = final_obs
        fresh_scalars["done"] = done
        return (nxt, carry), jax.vmap(layout.pack)(fresh_rows, fresh_scalars)

    def step_next(vstate, actions, pending):
        # The pending environments' step is computed and discarded (one program for the batch, no branch per env).
        state, carry = vstate
        nxt, rows, scalars, done = jax.vmap(core.step)(state, actions)
        scalars["done"] = done
        packed = jax.vmap(layout.pack)(rows, scalars)
        restart = functools.partial(start_packed, time_limits=state.env.time_limit)
        (nxt, packed), carry = autoreset(jnp.asarray(pending, bool), restart, (nxt, packed), carry)
        return (nxt, carry), packed

    _EGO_VECTOR[key] = (jax.jit(reset), jax.jit(step_same if same_step else step_next))
    return _EGO_VECTOR[key]


def _restart(done, start_batch, nxt, rows, scalars, carry):
    """The ego vector env's autoreset: where ``done``, the next episode's state, its first observation and
    ego slot replace the ended episode's (the step's other outputs stay those of the step just taken)."""

    def start(keys):
        fresh, fresh_rows, fresh_scalars = start_batch(keys)
        return fresh, fresh_rows["obs"], fresh_scalars["ego_slot"]

    (state, obs, ego_slot), carry = autoreset(done, start, (nxt, rows["obs"], scalars["ego_slot"]), carry)
    return (state, dict(rows, obs=obs), dict(scalars, ego_slot=ego_slot)), carry

