"""Builds a versioned env module's ``raw_env`` / ``parallel_env`` / ``env`` / ``configure`` from a registered
scenario."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from pettingzoo.utils import wrappers as pz_wrappers
from pettingzoo.utils.conversions import parallel_to_aec

from resp_env.env_types import EnvParams
from wrappers.multiprocess import check_fork_safe
from wrappers.pettingzoo_env import RespParallelEnv
from scenarios import make_scenario


def versioned(scenario_name: str, version: int, env_defaults: Callable[[object], dict] | None = None,
              task: str | None = None):
    """``(raw_env, parallel_env, env, configure)`` for ``scenario_name``; ``env_defaults(scenario)`` gives extra
    ``EnvParams`` defaults of this version (applied before the caller's keywords); ``configure(**keywords)`` is
    ``(scenario, params)`` of this version's keywords (what the Gymnasium face builds on). ``task`` names a task
    built on the scenario (``priority_intersection``: the env's name is ``<task>_v<version>``)."""
    name = f"{task or scenario_name}_v{version}"

    class raw_env(RespParallelEnv):
        __doc__ = f"""``{name}``: ``RespParallelEnv`` on the registered ``{scenario_name}`` scenario.

        Keywords: ``render_mode``; ``max_cycles`` (steps per episode: the horizon; default the scenario's);
        ``fixed_roster`` (default True: ``slot_<i>`` agents for the whole episode, per-occupant terminal flags in
        the infos; False: ``agent_<id>`` names that come and go); ``shared_reward`` (cooperative team reward);
        ``observation_frame`` (``"world"`` or ``"ego"``); ``action_scale`` (``"normalised"``, default, or
        ``"gamma"``: ``resp_env.spaces``); ``params`` (an ``EnvParams`` replacing all defaults;
        the keywords above still apply on top); any other keyword configures the scenario
        (``scenarios.make_scenario("{scenario_name}", **config)``)."""

        metadata = dict(RespParallelEnv.metadata, name=name)

        def __init__(self, render_mode: str | None = None, max_cycles: int | None = None, fixed_roster: bool = True,
                     shared_reward: bool | None = None, observation_frame: str | None = None,
                     params: EnvParams | None = None, action_scale: str = "normalised", **config):
            scenario, base = configured(scenario_name, env_defaults, max_cycles, shared_reward, observation_frame,
                                        params, **config)
            super().__init__(scenario, base, render_mode=render_mode, fixed_roster=fixed_roster,
                             action_scale=action_scale)

    raw_env.__name__ = raw_env.__qualname__ = "raw_env"

    def parallel_env(**kwargs) -> raw_env:
        """The ``ParallelEnv`` (keywords: ``raw_env``)."""
        return raw_env(**kwargs)

    def env(**kwargs):
        """The AEC env: ``parallel_to_aec(raw_env(**kwargs))`` with PettingZoo's standard wrappers (actions clipped
        to the Box, call order enforced)."""
        aec = parallel_to_aec(raw_env(**kwargs))
        aec = pz_wrappers.ClipOutOfBoundsWrapper(aec)
        return pz_wrappers.OrderEnforcingWrapper(aec)

    def configure(**keywords):
        """``(scenario, params)`` of this version for ``raw_env``'s scenario and params keywords."""
        return configured(scenario_name, env_defaults, **keywords)

    return raw_env, parallel_env, env, configure


def configured(scenario_name: str, env_defaults, max_cycles: int | None = None, shared_reward: bool | None = None,
               observation_frame: str | None = None, params: EnvParams | None = None, **config):
    """``(scenario, params)`` of a versioned env's keywords (``raw_env``'s docstring): the one place where the
    PettingZoo and Gymnasium faces turn their keywords into a scenario and ``EnvParams``."""
    check_fork_safe(f"{scenario_name} env")
    scenario = make_scenario(scenario_name, **config)
    fields = dict(env_defaults(scenario)) if env_defaults is not None else {}
    base = params if params is not None else scenario.default_params(**fields)
    changes = {}
    if max_cycles is not None:
        changes["horizon"] = int(max_cycles)
    if shared_reward is not None:
        changes["rewards"] = dataclasses.replace(base.rewards, shared=bool(shared_reward))
    if observation_frame is not None:
        changes["observation_frame"] = observation_frame
    if changes:
        base = EnvParams(**{**_fields_of(base), **changes})
    return scenario, base


def _fields_of(params: EnvParams) -> dict:
    return {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}
