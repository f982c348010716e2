"""The contract every scenario keeps (``Scenario``): a seeded scene generator with its env parameters.

A scenario is a hashable Equinox module (usable as a static argument of ``jax.jit``) that gives the scene an
episode starts from (``scenario(key) -> Scene``), the env parameters that scene is meant to run with
(``default_params``), the slots it needs (``max_agents``), its arrival process (``arrivals``; ``None``: nobody
enters after the start) and its drawing window (``extent``). The functional core needs only the first
(``resp_env.env.reset`` takes any ``key -> Scene`` or a ``Scene``); the host faces (``wrappers``) and the CLI need
all of them and take a ``Scenario``.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax

from resp_env.env_types import ArrivalProcess, EnvParams
from resp_env.types import Scene


class Scenario(eqx.Module):
    """Abstract base of the registered scenarios (module docstring)."""

    name: eqx.AbstractVar[str]

    @property
    @abc.abstractmethod
    def max_agents(self) -> int:
        """Agent slots the scenario's scenes need (its default ``EnvParams.max_agents``)."""

    @property
    def arrivals(self) -> ArrivalProcess | None:
        """The process that brings agents in during an episode; ``None``: only the start scene's agents."""
        return None

    @property
    @abc.abstractmethod
    def extent(self) -> tuple[float, float, float, float]:
        """Drawing window ``(xmin, xmax, ymin, ymax)`` (m)."""

    @abc.abstractmethod
    def __call__(self, key: jax.Array) -> Scene:
        """The start scene of the episode seeded by ``key``."""

    @abc.abstractmethod
    def default_params(self, **overrides) -> EnvParams:
        """Env parameters for this scenario's scenes; ``overrides`` replace any field."""

    def params_with(self, overrides: dict, **defaults) -> EnvParams:
        """``EnvParams`` built one way for every scenario: a slot for each agent it can hold (``max_agents``), its
        arrival process (``arrivals``), then the scenario's own ``defaults``; ``overrides`` (the caller's) replace
        any field. Subclasses' ``default_params`` call it."""
        fields = {"max_agents": self.max_agents, "arrivals": self.arrivals, **defaults, **overrides}
        return EnvParams(**fields)


def require_scenario(scenario, where: str) -> Scenario:
    """``scenario`` if it is a ``Scenario``; otherwise a ``TypeError`` naming ``where`` and how to make one."""
    if not isinstance(scenario, Scenario):
        raise TypeError(f"{where} needs a scenarios.Scenario (e.g. scenarios.make_scenario('intersection')), "
                        f"got {type(scenario).__name__}")
    return scenario
