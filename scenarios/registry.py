"""Scenarios registered by name: ``make_scenario("corridor", n_agents=4)`` -> a seeded generator ``key -> Scene``.

Every registered scenario is a ``scenarios.base.Scenario`` (the contract: ``__call__(key) -> Scene``, ``name``,
``max_agents``, ``arrivals``, ``extent``, ``default_params(**overrides) -> EnvParams``) built from its config.
"""

from __future__ import annotations

from scenarios.base import Scenario
from scenarios.corridor import CorridorConfig, CorridorScenario
from scenarios.intersection import IntersectionConfig, IntersectionScenario
from scenarios.merge import MergeConfig, MergeScenario

SCENARIOS: dict[str, tuple[type[Scenario], type]] = {
    "corridor": (CorridorScenario, CorridorConfig),
    "intersection": (IntersectionScenario, IntersectionConfig),
    "merge": (MergeScenario, MergeConfig),
}


def make_scenario(name: str, **config) -> Scenario:
    """The scenario registered as ``name``, configured by its config's fields (``CorridorConfig``, ...)."""
    try:
        scenario_cls, config_cls = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(sorted(SCENARIOS))}") from None
    return scenario_cls(config=config_cls(**config))

