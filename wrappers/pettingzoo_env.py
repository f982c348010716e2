"""PettingZoo ``ParallelEnv`` over the functional core (``resp_env.env``): dicts keyed by agent exist only here.

Versioned factories (``wrappers.envs.corridor_v0``, ``intersection_v0``: ``parallel_env()``, ``env()``,
``raw_env``) wrap this class; it also takes any scenario (a seeded generator ``key -> Scene``).

Rosters:

- dynamic (``fixed_roster=False``): agents are named ``agent_<id>`` by their integer id, unique within an episode
  and restarting at 0 every episode. An agent that arrives mid-episode appears in all five dicts of the step it
  arrives in (reward 0, not terminated, not truncated); one that terminates or is truncated appears a last time
  with the flag set, then leaves ``agents``. ``possible_agents`` has ``EnvParams.max_episode_agents`` names when
  that cap is set (arrivals stop at the cap), else ``max_agents + arrivals.max_per_step * horizon``. While the
  scene is empty but arrivals are still due the env advances to the next arrival inside the same step, so an
  episode runs until the horizon (``wrappers.host``).
- fixed (``fixed_roster=True``): one agent per slot, ``slot_<i>``, from reset to the end of the episode (for
  vectorising wrappers that reject late arrivals). ``infos[slot]["active"]`` and the observation's ``active``
  entry say whether the slot holds an agent; ``infos[slot]["agent_terminated"]`` / ``["agent_truncated"]`` flag
  the last step of the slot's occupant (``infos[slot]["agent_id"]`` names it). Inactive slots get reward 0 and
  ignore their actions. All slots are truncated at the time limit, or terminated together once no agent is left
  and none can arrive.

Spaces (cached, one object per agent, each seeded with ``reset seed + index``, the index being the agent id or
slot): observation ``Box(low, high, (12 + 6 k,), float32)`` with the finite bounds and layout of
``resp_env.observation``; action (``resp_env.spaces``) on ``action_scale``: ``"normalised"`` (default)
``Box(-1, 1, (1,))`` mapped to the agent's filter weight ``gamma + beta1`` on a log scale over the supported
range (``Box(-1, 1, (2,))`` of accelerations / ``u_max`` in ``control`` mode), or ``"gamma"``:
``Box(gamma_lo, gamma_hi, (1,))`` (``EnvParams.gamma_action_range``) / ``Box(-u_max, u_max, (2,))``. An active
agent missing from the actions dict acts with its sampled gamma (or its desired control). ``state()`` is the global state
(``resp_env.observation.global_state``, ``(N * 13,)``) in ``state_space``; the core's ``EnvState`` is
``core_state``.

Each ``step`` is one compiled call and one device -> host copy (``wrappers.host``); ``reset`` likewise.

Reward: ``resp_env.rewards`` (progress along the route, minus filter deviation and collision penalties, plus an
arrival bonus; ``RewardWeights.shared`` for the cooperative team reward). Infos per agent: ``u_des (2,)``,
``u_safe (2,)``, ``gamma``, ``slack``, ``min_distance`` (scene's smallest pairwise clearance, m), ``collision``,
``arrived``, ``active``, ``slot``, ``agent_id``, ``agent_terminated``, ``agent_truncated``, ``filter_ok``,
``filter_resolved``, ``filter_fallback`` (the step's filter solve was re-solved / replaced by the filter's safe
fallback, ``resp_env.filter``), ``filter_pruned_violation`` (pair pruning left out a pair that would have bound;
the step re-solved with it, ``resp_env.pruning``), ``arrivals_held`` (arrivals the admission rule held back this step, scene-wide):
``wrappers.host.INFO_KEYS``, the same on every face. Gamma actions are clipped
into ``EnvParams.gamma_action_range`` by the core.

``reset(seed, options)`` accepts ``options={"scene": Scene}`` (start from that scene: replays, counterfactuals)
and ``options={"key": k}`` (``k`` is the episode key, so the episode replays environment b of
``rollout(key, ...)`` when ``k = jax.random.split(key, n_envs)[b]`` and the agents act like the rollout's
policy); any other option key is refused with ``ValueError`` (except ``"options"``, the probe PettingZoo's API
tests send).
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax
import numpy as np
from pettingzoo import ParallelEnv

from resp_env.env_types import EnvParams, EnvState
from resp_env.observation import global_state
from resp_env.spaces import action_size, check_action_scale, global_state_space
from resp_env.spaces import action_space as make_action_space
from resp_env.spaces import observation_space as make_observation_space
from scenarios.base import require_scenario
from wrappers.host import (
    HostRecord,
    agent_info,
    announce_compile,
    checked_reset_options,
    compiled_reset,
    compiled_step,
    pettingzoo_layout,
    reset_keys,
    time_limit_of,
)
from wrappers.multiprocess import check_fork_safe
from wrappers.rendering import RENDER_MODES, HostRenderer, check_render_mode

# PettingZoo's api_test / parallel_api_test call reset(options={"options": 1}) to check that reset takes options;
# that probe is accepted (and ignored) so the conformance tests run. Every other unknown key is refused.
PETTINGZOO_PROBE_OPTION = "options"
_global_state_jit = jax.jit(global_state, static_argnums=(1,))


def roster_size(params: EnvParams) -> int:
    """How many distinct agents one dynamic-roster episode can hold (the length of ``possible_agents``)."""
    if params.arrivals is None or params.arrivals.max_per_step == 0:
        return params.max_agents
    if params.max_episode_agents is not None:
        return params.max_episode_agents
    return params.max_agents + params.arrivals.max_per_step * params.horizon


class RespParallelEnv(ParallelEnv):
    """Parallel multi-agent env over ``scenario`` (a seeded generator ``key -> Scene``, e.g. ``make_scenario``)."""

    metadata = {"render_modes": RENDER_MODES, "name": "resp_v0", "render_fps": 10, "is_parallelizable": True}

    def __init__(self, scenario, params: EnvParams | None = None, render_mode: str | None = None,
                 fixed_roster: bool = False, action_scale: str = "normalised"):
        check_fork_safe("RespParallelEnv")
        check_render_mode(render_mode)
        scenario = require_scenario(scenario, "RespParallelEnv")
        if params is None:
            params = scenario.default_params()
        self.scenario = scenario
        self.params = params
        self.render_mode = render_mode
        self.fixed_roster = fixed_roster
        self.action_scale = check_action_scale(action_scale)
        n = params.max_agents
        self.possible_agents = [f"slot_{i}" for i in range(n)] if fixed_roster else \
            [f"agent_{i}" for i in range(roster_size(params))]
        self.agents: list[str] = []
        self._fast_forward = (not fixed_roster) and params.arrivals is not None
        self._reset_fn = compiled_reset(params, scenario, self._fast_forward)
        self._step_fn = None  # compiled_step for the state's tree structure, set at the first reset
        self._layout = pettingzoo_layout(params, self._fast_forward)
        self.state_space = global_state_space(params)
        self._values = np.zeros((n, action_size(params)), np.float32)
        self._given = np.zeros(n, bool)
        self._obs_spaces: dict[str, gymnasium.spaces.Box] = {}
        self._action_spaces: dict[str, gymnasium.spaces.Box] = {}
        self._space_seed: int | None = None
        self._key = None
        self._stream = None
        self._state_leaves: tuple | None = None
        self._state_treedef = None
        self._slot_of: dict[str, int] = {}
        self._renderer = HostRenderer(scenario, params.gamma_action_range, self.metadata["render_fps"],
                                      params.filter.beta1, params.dt)
        self._gamma_shown: np.ndarray | None = None
        self._spawned: np.ndarray | None = None

    # ----- spaces -----------------------------------------------------------------------------------------------
    @staticmethod
    def _index(agent: str) -> int:
        return int(agent.rsplit("_", 1)[1])

    def _seed_space(self, space: gymnasium.spaces.Space, agent: str) -> None:
        if self._space_seed is not None:
            space.seed(self._space_seed + self._index(agent))

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        space = self._obs_spaces.get(agent)
        if space is None:
            space = make_observation_space(self.params)
            self._seed_space(space, agent)
            self._obs_spaces[agent] = space
        return space

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        space = self._action_spaces.get(agent)
        if space is None:
            space = make_action_space(self.params, self.action_scale)
            self._seed_space(space, agent)
            self._action_spaces[agent] = space
        return space

    @property
    def core_state(self) -> EnvState | None:
        """The core's ``EnvState`` of the running episode (None before the first reset)."""
        if self._state_leaves is None:
            return None
        return jax.tree_util.tree_unflatten(self._state_treedef, self._state_leaves)

    def state(self) -> np.ndarray:
        """The global state ``(N * 13,)`` float32 (``resp_env.observation.global_state``), in ``state_space``."""
        if self.core_state is None:
            raise RuntimeError("call reset() before state()")
        return np.asarray(_global_state_jit(self.core_state, self.params))

    # ----- episode ----------------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        check_fork_safe()
        options = checked_reset_options(options, ignored=(PETTINGZOO_PROBE_OPTION,))
        scene = options.get("scene")
        if seed is not None:
            self._space_seed = int(seed)
            for name, space in list(self._obs_spaces.items()) + list(self._action_spaces.items()):
                self._seed_space(space, name)
        self._key, episode_key = reset_keys(self._key, seed, options)
        announce_compile(self._reset_fn, f"{self.scenario.name} reset")
        state, self._stream, packed = self._reset_fn(episode_key, scene=scene, time_limit=time_limit_of(self.params))
        leaves, treedef = jax.tree_util.tree_flatten(state)
        if self._state_treedef is None or treedef != self._state_treedef:
            self._state_treedef = treedef
            self._step_fn = compiled_step(self.params, self._fast_forward, treedef, self.action_scale)
        self._state_leaves = tuple(leaves)
        rec = self._unpack(packed)
        present = rec.flag("present")
        ids = rec["spawned_id"].astype(np.int64)
        obs = rec["obs"]
        self._gamma_shown = rec["gamma"]
        self._spawned = np.zeros_like(present)
        slots = range(self.params.max_agents) if self.fixed_roster else np.nonzero(present)[0]
        self._slot_of = {self._name(int(s), int(ids[s])): int(s) for s in slots}
        self.agents = list(self._slot_of)
        observations = {a: obs[s] for a, s in self._slot_of.items()}
        infos = {a: agent_info(rec, s, s, int(ids[s]), bool(present[s]), False, False) for a, s in self._slot_of.items()}
        if self.render_mode == "human":
            self.render()
        return observations, infos

    def _name(self, slot: int, agent_id: int) -> str:
        return f"slot_{slot}" if self.fixed_roster else f"agent_{agent_id}"

    def _unpack(self, packed) -> HostRecord:
        return self._layout.unpack(np.asarray(packed))  # the one device -> host copy of the call

    def _fill_actions(self, actions: dict[str, Any]) -> None:
        values, given = self._values, self._given
        given[:] = False
        width = values.shape[1]
        for agent, action in actions.items():
            slot = self._slot_of.get(agent)
            if slot is None:
                raise KeyError(f"action for {agent!r}, which is not an active agent")
            value = np.asarray(action, np.float32).reshape(width)
            if not np.isfinite(value).all():
                raise ValueError(f"non-finite action {action!r} for {agent!r}")
            values[slot] = value
            given[slot] = True

    def step(self, actions: dict[str, Any]):
        check_fork_safe()
        if self._state_leaves is None:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            return {}, {}, {}, {}, {}
        self._fill_actions(actions)
        announce_compile(self._step_fn, f"{self.scenario.name} step")
        self._state_leaves, packed = self._step_fn(self._stream, self._state_leaves, self._values, self._given)
        rec = self._unpack(packed)
        acted, spawned = rec.flag("acted"), rec.flag("spawned")
        obs = rec["obs"]
        # Python lists, converted once: indexing numpy per agent and converting each scalar cost more than the step.
        terminated, truncated = rec.flag("terminated").tolist(), rec.flag("truncated").tolist()
        reward, acted_id, spawned_id = rec["reward"].tolist(), rec["acted_id"].tolist(), rec["spawned_id"].tolist()
        episode_done = bool(rec["episode_done"] > 0.5)
        self._gamma_shown = rec["gamma"]
        self._spawned = spawned
        observations, rewards, terminations, truncations, infos = {}, {}, {}, {}, {}
        if self.fixed_roster:
            time_up = rec["time"] >= self.params.horizon
            present_after = rec.flag("present")
            for s in range(self.params.max_agents):
                name = f"slot_{s}"
                observations[name] = obs[s]
                rewards[name] = float(reward[s]) if acted[s] else 0.0
                terminations[name] = bool(episode_done and not time_up)
                truncations[name] = bool(time_up)
                agent_id = int(acted_id[s] if acted[s] else spawned_id[s])
                infos[name] = agent_info(rec, s, s, agent_id, bool(present_after[s] or acted[s]),
                                         bool(terminated[s]), bool(truncated[s]))
            self._slot_of = {} if episode_done else {f"slot_{s}": s for s in range(self.params.max_agents)}
        else:
            next_slots = {}
            for s in np.nonzero(acted)[0]:
                name = f"agent_{int(acted_id[s])}"
                term = bool(terminated[s])
                trunc = bool(truncated[s]) or (episode_done and not term)
                observations[name] = obs[s]
                rewards[name] = float(reward[s])
                terminations[name] = term
                truncations[name] = trunc
                infos[name] = agent_info(rec, s, int(s), int(acted_id[s]), True, term, trunc)
                if not (term or trunc):
                    next_slots[name] = int(s)
            arrived_obs = rec["obs_arrived"] if self._fast_forward else obs
            for s in np.nonzero(spawned)[0]:
                agent_id = int(spawned_id[s])
                name = f"agent_{agent_id}"
                observations[name] = arrived_obs[s]
                rewards[name] = 0.0
                terminations[name] = False
                truncations[name] = episode_done
                infos[name] = agent_info(rec, s, int(s), agent_id, True, False, episode_done)
                if not episode_done:
                    next_slots[name] = int(s)
            self._slot_of = next_slots
        self.agents = list(self._slot_of)
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    # ----- rendering --------------------------------------------------------------------------------------------
    def render(self):
        # Slots that acted show the gamma they used; fresh arrivals the gamma they drew.
        return self._renderer.render(
            self.render_mode, self.core_state,
            lambda state: np.where(self._spawned, np.asarray(state.gamma), self._gamma_shown))

    def close(self):
        self._renderer.close()
