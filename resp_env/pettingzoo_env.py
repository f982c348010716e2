"""PettingZoo ``ParallelEnv`` over the functional core (``resp_env.env``): dicts keyed by agent exist only here.

Agents are named ``agent_<id>`` by their never-reused integer id; an agent that arrives mid-episode appears in
all five dicts of the step it arrives in (reward 0, not terminated, not truncated) and one that terminates or is
truncated appears a last time with the flag set, then leaves ``agents``. ``possible_agents`` lists every name an
episode can use (initial slots plus ``arrivals.max_per_step`` per step up to the horizon).

``fixed_roster=True`` instead exposes one agent per slot, ``slot_<i>``, from reset to the end of the episode
(for vectorising wrappers that reject late arrivals): the observation's ``active`` entry and ``infos["active"]``
say whether the slot holds an agent; inactive slots get reward 0 and ignore their actions. All slots are
truncated at the time limit, or terminated together once no agent is left and none can arrive.

Spaces (cached, one object per agent, each seeded with ``reset seed + index`` where index is the agent id, or
the slot in the fixed roster): observation ``Box(-inf, inf, (12 + 6 k,), float32)`` (layout:
``resp_env.observation``); action ``Box(gamma_lo, gamma_hi, (1,))`` in ``responsibility`` mode or
``Box(-u_max, u_max, (2,))`` in ``control`` mode. An active agent missing from the actions dict acts with its
sampled gamma (or its desired control).

Reward: ``resp_env.rewards`` (progress along the route, minus filter deviation and collision penalties, plus an
arrival bonus). Infos per agent: ``u_des (2,)``, ``u_safe (2,)``, ``gamma``, ``slack``, ``min_distance`` (scene's
smallest pairwise clearance, m), ``collision``, ``arrived``, ``active``, ``slot``, ``agent_id``,
``filter_resolved`` and ``filter_fallback`` (this step's filter solve was re-solved / replaced by the safe
fallback, ``resp_env.filter``). Gamma actions are clipped into the action space ``GAMMA_RANGE`` by the env.

``reset(seed, options={"scene": Scene})`` starts from the given scene (replays, counterfactuals);
``options={"key": k}`` uses ``k`` as the episode key, so the episode replays environment b of
``rollout(key, ...)`` when ``k = jax.random.split(key, n_envs)[b]`` and the agents act like the rollout's policy.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from pettingzoo import ParallelEnv

from resp_env.env import reset as core_reset
from resp_env.env import step as core_step
from resp_env.env_types import EnvParams, EnvState
from resp_env.observation import observation_size
from resp_env.render import SceneRenderer, extent_of
from resp_env.rollout import default_policy, step_key_stream
from resp_env.types import Scene

_reset_jit = jax.jit(core_reset, static_argnums=(1, 2))
_reset_scene_jit = jax.jit(lambda key, scene, params: core_reset(key, params, scene), static_argnums=(2,))
_step_jit = jax.jit(core_step, static_argnums=(3,))
_default_actions_jit = jax.jit(lambda state, params: default_policy(params)(None, None, state, params), static_argnums=(1,))


class RespParallelEnv(ParallelEnv):
    """Parallel multi-agent env over ``scenario`` (a seeded generator ``key -> Scene``, e.g. ``make_scenario``)."""

    metadata = {"render_modes": ["rgb_array", "human"], "name": "resp_v0", "render_fps": 10, "is_parallelizable": True}

    def __init__(self, scenario, params: EnvParams | None = None, render_mode: str | None = None, fixed_roster: bool = False):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}; choose one of {self.metadata['render_modes']}")
        if params is None:
            params = scenario.default_params() if hasattr(scenario, "default_params") else EnvParams()
        self.scenario = scenario
        self.params = params
        self.render_mode = render_mode
        self.fixed_roster = fixed_roster
        n = params.max_agents
        if fixed_roster:
            self.possible_agents = [f"slot_{i}" for i in range(n)]
        else:
            per_step = params.arrivals.max_per_step if params.arrivals is not None else 0
            self.possible_agents = [f"agent_{i}" for i in range(n + per_step * params.horizon)]
        self.agents: list[str] = []
        self._obs_dim = observation_size(params)
        self._obs_spaces: dict[str, gymnasium.spaces.Box] = {}
        self._action_spaces: dict[str, gymnasium.spaces.Box] = {}
        self._space_seed: int | None = None
        self._key = None
        self.state: EnvState | None = None
        self._slot_of: dict[str, int] = {}
        self._renderer: SceneRenderer | None = None
        self._human_figure = None
        self._last_gamma = None

    # ----- spaces -----------------------------------------------------------------------------------------------
    def _index(self, agent: str) -> int:
        return int(agent.rsplit("_", 1)[1])

    def _seed_space(self, space: gymnasium.spaces.Space, agent: str) -> None:
        if self._space_seed is not None:
            space.seed(self._space_seed + self._index(agent))

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        space = self._obs_spaces.get(agent)
        if space is None:
            space = gymnasium.spaces.Box(-np.inf, np.inf, (self._obs_dim,), np.float32)
            self._seed_space(space, agent)
            self._obs_spaces[agent] = space
        return space

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        space = self._action_spaces.get(agent)
        if space is None:
            if self.params.action_mode == "responsibility":
                lo, hi = self.params.gamma_action_range
                space = gymnasium.spaces.Box(lo, hi, (1,), np.float32)
            else:
                u = self.params.filter.u_max
                space = gymnasium.spaces.Box(-u, u, (2,), np.float32)
            self._seed_space(space, agent)
            self._action_spaces[agent] = space
        return space

    # ----- episode ----------------------------------------------------------------------------------------------
    def _name(self, slot: int, agent_id: int) -> str:
        return f"slot_{slot}" if self.fixed_roster else f"agent_{agent_id}"

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
            self._space_seed = int(seed)
            for name, space in list(self._obs_spaces.items()) + list(self._action_spaces.items()):
                self._seed_space(space, name)
        elif self._key is None:
            self._key = jax.random.PRNGKey(np.random.SeedSequence().entropy % (2**31))
        self._key, k_reset = jax.random.split(self._key)
        if (options or {}).get("key") is not None:
            k_reset = jnp.asarray(options["key"])
        self._step_stream = step_key_stream(k_reset)
        scene = (options or {}).get("scene")
        if scene is not None and not isinstance(scene, Scene):
            raise TypeError(f"options['scene'] must be a resp_env.types.Scene, got {type(scene).__name__}")
        if scene is not None:
            self.state, obs = _reset_scene_jit(k_reset, scene, self.params)
        else:
            self.state, obs = _reset_jit(k_reset, self.params, self.scenario)
        obs = np.asarray(obs)
        present = np.asarray(self.state.present)
        ids = np.asarray(self.state.agent_id)
        gamma = np.asarray(self.state.gamma)
        self._last_gamma = gamma
        slots = range(self.params.max_agents) if self.fixed_roster else np.nonzero(present)[0]
        self._slot_of = {self._name(int(s), int(ids[s])): int(s) for s in slots}
        self.agents = list(self._slot_of)
        observations = {a: obs[s] for a, s in self._slot_of.items()}
        zeros2 = np.zeros(2, np.float32)
        infos = {
            a: self._agent_info(s, ids[s], present[s], zeros2, zeros2, gamma[s], 0.0, self._min_gap(), False, False)
            for a, s in self._slot_of.items()
        }
        if self.render_mode == "human":
            self.render()
        return observations, infos

    def _min_gap(self) -> float:
        from resp_env.env import pairwise_clearance

        gap, _ = pairwise_clearance(self.state.states, self.state.radii, self.state.present)
        return float(gap)

    @staticmethod
    def _agent_info(slot, agent_id, active, u_des, u_safe, gamma, slack, min_distance, collision, arrived) -> dict:
        return {
            "u_des": np.asarray(u_des, np.float32),
            "u_safe": np.asarray(u_safe, np.float32),
            "gamma": float(gamma),
            "slack": float(slack),
            "min_distance": float(min_distance),
            "collision": bool(collision),
            "arrived": bool(arrived),
            "active": bool(active),
            "slot": int(slot),
            "agent_id": int(agent_id),
            "filter_resolved": False,
            "filter_fallback": False,
        }

    def _action_array(self, actions: dict[str, Any]) -> jnp.ndarray:
        default = np.array(_default_actions_jit(self.state, self.params))
        for agent, action in actions.items():
            slot = self._slot_of.get(agent)
            if slot is None:
                raise KeyError(f"action for {agent!r}, which is not an active agent")
            value = np.asarray(action, default.dtype).reshape(default.shape[1:])
            if not np.all(np.isfinite(value)):
                raise ValueError(f"non-finite action {action!r} for {agent!r}")
            default[slot] = value
        return jnp.asarray(default)

    def step(self, actions: dict[str, Any]):
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        if not self.agents:
            return {}, {}, {}, {}, {}
        _, k_step = jax.random.split(jax.random.fold_in(self._step_stream, int(self.state.time)))
        was_present = np.asarray(self.state.present)
        self.state, obs, rewards, terminated, truncated, info = _step_jit(
            k_step, self.state, self._action_array(actions), self.params
        )
        obs, rewards = np.asarray(obs), np.asarray(rewards)
        terminated, truncated = np.asarray(terminated), np.asarray(truncated)
        ids, acted, spawned = np.asarray(info.agent_id), np.asarray(info.acted), np.asarray(info.spawned)
        u_des, u_safe, gamma = np.asarray(info.u_des), np.asarray(info.u_safe), np.asarray(info.gamma)
        slack, min_distance = float(info.slack), float(info.min_distance)
        collided, arrived = np.asarray(info.collided), np.asarray(info.arrived)
        episode_done = bool(info.episode_done)
        self._last_gamma = np.where(spawned, np.asarray(self.state.gamma), gamma)
        now_present = np.asarray(self.state.present)

        if self.fixed_roster:
            slots = list(range(self.params.max_agents))
            time_up = bool(np.asarray(self.state.time) >= self.params.horizon)
            term_flags = {s: (not time_up) and episode_done for s in slots}
            trunc_flags = {s: time_up for s in slots}
            reward_of = {s: float(rewards[s]) if was_present[s] else 0.0 for s in slots}
            active = {s: bool(now_present[s] or acted[s]) for s in slots}
        else:
            slots = [int(s) for s in np.nonzero(acted | spawned)[0]]
            term_flags = {s: bool(terminated[s]) for s in slots}
            trunc_flags = {s: bool(truncated[s]) or (episode_done and not terminated[s]) for s in slots}
            reward_of = {s: float(rewards[s]) for s in slots}
            active = {s: True for s in slots}
        names = {s: self._name(s, int(ids[s]) if ids[s] >= 0 else -1) for s in slots}
        observations = {names[s]: obs[s] for s in slots}
        rewards_d = {names[s]: reward_of[s] for s in slots}
        terminations = {names[s]: term_flags[s] for s in slots}
        truncations = {names[s]: trunc_flags[s] for s in slots}
        infos = {
            names[s]: self._agent_info(
                s, ids[s], active[s], u_des[s], u_safe[s], self._last_gamma[s], slack, min_distance, collided[s], arrived[s]
            )
            for s in slots
        }
        for agent_info in infos.values():  # the scene's filter report
            agent_info.update(filter_resolved=bool(info.filter_resolved), filter_fallback=bool(info.filter_fallback))
        self._slot_of = {names[s]: s for s in slots if not (terminations[names[s]] or truncations[names[s]])}
        self.agents = list(self._slot_of)
        if self.render_mode == "human":
            self.render()
        return observations, rewards_d, terminations, truncations, infos

    # ----- rendering --------------------------------------------------------------------------------------------
    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if self.state is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            extent = getattr(self.scenario, "extent", None)
            if extent is None:
                extent = extent_of(np.asarray(self.state.route), np.asarray(self.state.present))
            self._renderer = SceneRenderer(extent, gamma_range=self.params.gamma_action_range)
        state = self.state
        gamma = self._last_gamma if self._last_gamma is not None else np.asarray(state.gamma)
        self._renderer.draw(
            state.states, state.present, state.radii, gamma, np.asarray(state.route), title=f"t = {int(state.time)}"
        )
        frame = self._renderer.rgb()
        if self.render_mode == "rgb_array":
            return frame
        self._show(frame)
        return None

    def _show(self, frame: np.ndarray) -> None:
        """Display in a window when an interactive matplotlib backend is available; headless runs draw only."""
        import matplotlib

        backend = matplotlib.get_backend().lower()
        if backend in ("agg", "pdf", "ps", "svg", "cairo", "template") or "inline" in backend:
            return
        import matplotlib.pyplot as plt

        if self._human_figure is None:
            self._human_figure = plt.figure("resp")
            self._human_image = self._human_figure.add_subplot(111).imshow(frame)
            self._human_figure.axes[0].set_axis_off()
        else:
            self._human_image.set_data(frame)
        plt.pause(1.0 / self.metadata["render_fps"])

    def close(self):
        if self._human_figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._human_figure)
            self._human_figure = None
        self._renderer = None
