"""Scenarios registered by name: ``make_scenario("corridor", n_agents=4)`` -> a seeded generator ``key -> Scene``.

Every registered scenario is a hashable module (usable as a static argument of ``jax.jit``) with
``__call__(key) -> Scene``, ``name``, ``max_agents``, ``arrivals`` (an ``ArrivalProcess`` or None), ``extent``
(drawing window) and ``default_params(**overrides) -> EnvParams``.
"""

from __future__ import annotations

from typing import Callable

from scenarios.corridor import CorridorConfig, CorridorScenario
from scenarios.intersection import IntersectionConfig, IntersectionScenario

SCENARIOS: dict[str, tuple[Callable, type]] = {
    "corridor": (CorridorScenario, CorridorConfig),
    "intersection": (IntersectionScenario, IntersectionConfig),
}


def make_scenario(name: str, **config):
    """The scenario registered as ``name``, configured by its config's fields (``CorridorConfig``, ...)."""
    try:
        scenario_cls, config_cls = SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(sorted(SCENARIOS))}") from None
    return scenario_cls(config=config_cls(**config))

