"""scenarios package of resp: seeded scene generators registered by name (``make_scenario``)."""

from scenarios.base import Scenario
from scenarios.corridor import CorridorConfig, CorridorScenario, corridor_scene
from scenarios.intersection import IntersectionArrivals, IntersectionConfig, IntersectionScenario, intersection_scene
from scenarios.merge import MergeArrivals, MergeConfig, MergeScenario, merge_scene
from scenarios.registry import SCENARIOS, make_scenario

__all__ = [
    "Scenario",
    "CorridorConfig", "CorridorScenario", "corridor_scene",
    "IntersectionArrivals", "IntersectionConfig", "IntersectionScenario", "intersection_scene",
    "MergeArrivals", "MergeConfig", "MergeScenario", "merge_scene",
    "SCENARIOS", "make_scenario",
]
