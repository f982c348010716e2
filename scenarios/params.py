"""The env parameters of a registered scenario, built one way for every scenario (``default_params``)."""

from __future__ import annotations

from resp_env.env_types import EnvParams


def scenario_params(scenario, overrides: dict, **defaults) -> EnvParams:
    """``EnvParams`` for ``scenario``: a slot for each agent it can hold (``scenario.max_agents``), its arrival
    process (``scenario.arrivals``), then its own ``defaults``; ``overrides`` (the caller's) replace any field."""
    fields = {"max_agents": scenario.max_agents, "arrivals": scenario.arrivals, **defaults, **overrides}
    return EnvParams(**fields)
