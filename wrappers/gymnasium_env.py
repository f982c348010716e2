"""A single-agent ``gymnasium.Env`` over the functional core: one controlled ego among a population.

Registered as ``resp/Corridor-v0`` and ``resp/Intersection-v0`` (``wrappers.registration``)::

    import gymnasium, wrappers
    env = gymnasium.make("resp/Intersection-v0", max_agents=6, others="law", render_mode="rgb_array")

The episode's logic is ``wrappers.ego.EgoCore`` (the ego, the population, ``terminated`` / ``truncated``);
this class jits its ``start`` / ``step`` for one environment (one compiled call and one device -> host copy a
step) and ``wrappers.vector.EgoVectorEnv`` vmaps the same functions (``gymnasium.make_vec``).

- observation: the ego's observation row, ``Box (D,)`` (``resp_env.observation``);
- action: ``Box(-1, 1, (1,))`` on the normalised scale (``resp_env.spaces``; ``action_scale="gamma"`` for the
  raw gamma), the same space as each agent of the PettingZoo envs;
- reward: the ego's (``shared_reward=True``: the team's);
- ``terminated``: the ego arrived, or collided (``terminate_on_collision``); ``truncated``: the time limit
  (``max_cycles``), or the env's episode ended while the ego was in it;
- ``info``: the keys of the PettingZoo env's infos (``wrappers.host.INFO_KEYS``) for the ego;
- ``reset(seed=, options=)``: ``seed`` gives the episode key ``wrappers.host.episode_keys_of_seeds`` (the same
  episode as the PettingZoo env reset with that seed); ``options={"scene": Scene}`` starts from a scene,
  ``options={"key": k}`` from an episode key; other keys are refused.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax
import numpy as np

from resp_env.env_types import EnvParams
from resp_env.spaces import action_space, check_action_scale, observation_space
from scenarios.base import require_scenario
from wrappers.ego import EgoCore, ego_layout
from wrappers.host import (
    agent_info,
    announce_compile,
    cache_key,
    checked_reset_options,
    reset_keys,
    time_limit_of,
)
from wrappers.population import LAW, load_population
from wrappers.multiprocess import check_fork_safe
from wrappers.rendering import RENDER_MODES, HostRenderer, check_render_mode



_COMPILED: dict = {}


def compiled_ego(core: EgoCore):
    """``(start(key, scene, time_limit), step(state, action))`` of ``core`` jitted, each returning the packed ego record
    (``ego_layout``); cached by configuration (a population holding arrays by identity)."""
    core = core.compiled()  # every horizon shares the program: start takes it as a value
    key = cache_key(core)
    if key not in _COMPILED:
        _COMPILED[key] = _compile(core)
    return _COMPILED[key]


def _compile(core: EgoCore):
    layout = ego_layout(core.params)

    def start(key, scene, time_limit):
        state, rows, scalars = core.start(key, scene, time_limit)
        return state, layout.pack(rows, scalars)

    def step(state, action):
        state, rows, scalars, _ = core.step(state, action)
        return state, layout.pack(rows, scalars)

    return jax.jit(start), jax.jit(step)


class RespGymEnv(gymnasium.Env):
    """The single-agent view of ``scenario`` (module docstring). ``ego_slot``: the slot whose agent at reset is
    the ego (``None``: the first arrival); ``others``: the population's gamma source (``wrappers.population``:
    ``"law"``, ``"fixed:VALUE"``, a run folder, or a policy)."""

    metadata = {"render_modes": RENDER_MODES, "render_fps": 10}

    def __init__(self, scenario, params: EnvParams | None = None, ego_slot: int | None = None, others: Any = LAW,
                 render_mode: str | None = None, action_scale: str = "normalised"):
        check_fork_safe("RespGymEnv")
        scenario = require_scenario(scenario, "RespGymEnv")
        if params is None:
            params = scenario.default_params()
        self.scenario = scenario
        self.params = params
        self.render_mode = check_render_mode(render_mode)
        self.action_scale = check_action_scale(action_scale)
        self.core = EgoCore(scenario=scenario, params=params, population=load_population(others, params),
                            ego_slot=ego_slot, action_scale=action_scale)
        self.observation_space = observation_space(params)
        self.action_space = action_space(params, action_scale)
        self._layout = ego_layout(params)
        self._start, self._step = compiled_ego(self.core)
        self._key = None
        self._state = None
        self._done = False
        self._renderer = HostRenderer(scenario, params.gamma_action_range, self.metadata["render_fps"],
                                      params.filter.beta1, params.dt)
        self._ego = (0, 0.0, -1)  # (slot, gamma used, agent id) of the ego, from the last record

    @property
    def core_state(self):
        """The core's ``EnvState`` of the running episode (None before the first reset)."""
        return None if self._state is None else self._state.env

    def _observe(self, packed, reset: bool = False):
        """The ego's record of a call; keeps ``(slot, gamma, agent id)`` of the ego for ``render`` and infos."""
        rec = self._layout.unpack(np.asarray(packed))  # the one device -> host copy of the call
        slot = int(rec["ego_slot"])
        agent_id = int(rec["spawned_id"][0]) if reset else self._ego[2]
        self._ego = (slot, float(rec["gamma"][0]), agent_id)
        return rec, slot

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        check_fork_safe()
        super().reset(seed=seed)
        options = checked_reset_options(options)
        scene = options.get("scene")
        if seed is not None:
            self.action_space.seed(int(seed))
        self._key, episode_key = reset_keys(self._key, seed, options)
        announce_compile(self._start, f"{self.scenario.name} reset")
        self._state, packed = self._start(episode_key, scene, time_limit_of(self.params))
        self._done = False
        rec, slot = self._observe(packed, reset=True)
        info = agent_info(rec, 0, slot, self._ego[2], bool(rec.flag("present")[0]), False, False)
        if self.render_mode == "human":
            self.render()
        return rec["obs"][0].copy(), info

    def step(self, action):
        check_fork_safe()
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the ego's episode is over: call reset()")
        action = np.asarray(action, np.float32).reshape(self.action_space.shape)
        if not np.isfinite(action).all():
            raise ValueError(f"non-finite action {action!r}")
        announce_compile(self._step, f"{self.scenario.name} step")
        self._state, packed = self._step(self._state, action)
        rec, slot = self._observe(packed)
        terminated, truncated = bool(rec.flag("terminated")[0]), bool(rec.flag("truncated")[0])
        self._done = terminated or truncated
        acted = bool(rec.flag("acted")[0])
        info = agent_info(rec, 0, slot, self._ego[2], acted, terminated, truncated)
        if self.render_mode == "human":
            self.render()
        rewarded = acted or self.core.follows_episode  # the team's reward goes on after the ego has left
        return rec["obs"][0].copy(), float(rec["reward"][0]) if rewarded else 0.0, terminated, truncated, info

    def render(self):
        def gamma_of(state):
            slot, ego_gamma, _ = self._ego
            gamma = np.asarray(state.gamma).copy()  # the ego shows the gamma it acted with
            gamma[slot] = ego_gamma
            return gamma

        return self._renderer.render(self.render_mode, None if self._state is None else self._state.env, gamma_of,
                                     ego_id=self._ego[2])

    def close(self):
        self._renderer.close()


# ----- the registered ids' entry points -----------------------------------------------------------------------------
def make_env(version: str, render_mode: str | None = None, ego_slot: int | None = None, others: Any = LAW,
             action_scale: str = "normalised", **keywords) -> RespGymEnv:
    """``RespGymEnv`` of the versioned module ``wrappers.envs.<version>`` (``corridor_v0``, ``intersection_v0``);
    ``keywords``: that module's scenario and params keywords (``max_cycles``, ``shared_reward``,
    ``observation_frame``, ``params``, the scenario's config)."""
    scenario, params = versioned_config(version, **keywords)
    return RespGymEnv(scenario, params, ego_slot=ego_slot, others=others, render_mode=render_mode,
                      action_scale=action_scale)


def versioned_config(version: str, **keywords):
    """``(scenario, params)`` of ``wrappers.envs.<version>.configure(**keywords)``."""
    import importlib

    module = importlib.import_module(f"wrappers.envs.{version}")
    return module.configure(**keywords)
