"""A gymnax face of the single-agent view: ``gymnax.environments.environment.Environment`` over the same core as
the Gymnasium ids (``wrappers.ego.EgoCore``), so any gymnax-based trainer (rejax, purejaxrl) runs on it unchanged::

    from wrappers.gymnax import make
    env, env_params = make("resp/PriorityIntersection-v0")
    obs, state = env.reset(key, env_params)
    obs, state, reward, done, info = env.step(key, state, action, env_params)

- ``reset_env(key, params)``: ``key`` is the episode key (``EgoCore.start``); the episode of a Gymnasium
  ``reset(seed=s)`` is ``reset_env(wrappers.host.episode_keys_of_seeds([s])[1][0], params)``.
- ``step_env(key, state, action, params)``: the ego acts with ``action (1,)`` on the normalised scale; the other
  agents act with the id's population (``wrappers.population``); ``key`` is unused (the episode's step keys come
  from its episode key, as on every face). ``done`` is the ego's end (terminated or truncated, the gymnax < 1
  convention that rejax expects); ``info`` holds ``terminated``, ``truncated``, ``collided``, ``arrived``.
- ``default_params``: ``RespGymnaxParams(max_steps_in_episode=<the id's max_cycles>)``. The horizon is traced
  (``EnvState.time_limit``), so a new ``max_steps_in_episode`` compiles nothing new.
- ``observation_space`` / ``action_space``: the Gymnasium id's, as ``gymnax.environments.spaces.Box``.

Needs the ``rl`` extra (``pip install -e '.[rl]'``: gymnax < 1, whose ``step`` returns ``done``, and rejax).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from gymnax.environments import environment, spaces

from resp_env.observation import observation_bounds
from resp_env.spaces import action_space as gymnasium_action_space
from wrappers.ego import EgoCore, EgoState
from wrappers.population import LAW, load_population
from wrappers.gymnasium_env import versioned_config
from wrappers.registration import ENV_IDS, ID_DEFAULTS


@struct.dataclass
class RespGymnaxParams(environment.EnvParams):
    """The face's traced parameters: the episode's step limit."""

    max_steps_in_episode: int = 300


@struct.dataclass
class RespGymnaxState:
    """The ego view's state (``EgoState``) and the steps taken."""

    ego: EgoState
    time: jax.Array


class RespGymnaxEnv(environment.Environment):
    """The single-agent view of ``scenario`` under ``params`` (module docstring); ``others``: the population
    (``wrappers.population``), ``ego_slot`` as in ``wrappers.gymnasium_env.RespGymEnv``."""

    def __init__(self, scenario, params, others: Any = LAW, ego_slot: int | None = None, name: str = "resp"):
        super().__init__()
        if params.action_mode != "responsibility":
            raise ValueError("the gymnax face acts in responsibility mode (one gamma per step)")
        self.core = EgoCore(scenario=scenario, params=params, population=load_population(others, params),
                            ego_slot=ego_slot).compiled()
        self._horizon = int(params.horizon)
        self._name = name
        low, high = observation_bounds(params)
        self._obs_low, self._obs_high = low, high
        box = gymnasium_action_space(params, "normalised")
        self._act_low, self._act_high = np.asarray(box.low, np.float32), np.asarray(box.high, np.float32)

    @property
    def name(self) -> str:
        return self._name

    @property
    def num_actions(self) -> int:
        return int(self._act_low.shape[0])

    @property
    def default_params(self) -> RespGymnaxParams:
        return RespGymnaxParams(max_steps_in_episode=self._horizon)

    def reset_env(self, key: jax.Array, params: RespGymnaxParams) -> tuple[jax.Array, RespGymnaxState]:
        ego, rows, _ = self.core.start(key, None, params.max_steps_in_episode)
        return rows["obs"][0], RespGymnaxState(ego=ego, time=jnp.zeros((), jnp.int32))

    def step_env(self, key: jax.Array, state: RespGymnaxState, action: jax.Array,
                 params: RespGymnaxParams) -> tuple[jax.Array, RespGymnaxState, jax.Array, jax.Array, dict]:
        action = jnp.reshape(jnp.asarray(action, jnp.float32), (self.num_actions,))
        ego, rows, _, done = self.core.step(state.ego, action)
        time = state.time + 1
        acted = rows["acted"][0]
        reward = jnp.where(acted | self.core.follows_episode, rows["reward"][0], 0.0).astype(jnp.float32)
        done = done | (time >= params.max_steps_in_episode)
        info = {"terminated": rows["terminated"][0], "truncated": rows["truncated"][0],
                "collided": rows["collided"][0], "arrived": rows["arrived"][0]}
        return rows["obs"][0], RespGymnaxState(ego=ego, time=time), reward, done, info

    def observation_space(self, params: RespGymnaxParams | None = None) -> spaces.Box:
        return spaces.Box(jnp.asarray(self._obs_low), jnp.asarray(self._obs_high), self._obs_low.shape, jnp.float32)

    def action_space(self, params: RespGymnaxParams | None = None) -> spaces.Box:
        return spaces.Box(jnp.asarray(self._act_low), jnp.asarray(self._act_high), self._act_low.shape, jnp.float32)


def make(env_id: str, others: Any = None, ego_slot: int | None = None, **keywords) -> tuple[RespGymnaxEnv, RespGymnaxParams]:
    """``(env, env_params)`` of a registered Gymnasium id (``wrappers.registration.ENV_IDS``), with that id's
    defaults (its population) and ``keywords`` (``max_cycles``, the scenario's config, ...), like ``gymnax.make``."""
    if env_id not in ENV_IDS:
        raise ValueError(f"unknown env id {env_id!r}; choose one of {', '.join(ENV_IDS)}")
    if others is None:
        others = ID_DEFAULTS.get(env_id, {}).get("others", LAW)
    scenario, params = versioned_config(ENV_IDS[env_id], **keywords)
    env = RespGymnaxEnv(scenario, params, others=others, ego_slot=ego_slot, name=env_id)
    return env, env.default_params
