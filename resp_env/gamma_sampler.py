"""The gamma sampler: draws every agent's responsibility weight, per episode or per step.

Rollouts with sampled gammas are how synthetic datasets with ground-truth gamma are made, so the sampled value is
kept in ``EnvState.gamma`` and reported in the step infos and trajectories.

Kinds: ``fixed`` (every agent ``value``), ``uniform`` (i.i.d. ``U(low, high)``), ``corridor_bimodal`` (the
synthetic experiment's law, ``resp_env.gamma_laws``, conditioned on the first two slots' x-distance) and
``priority_road`` (the synthetic intersection's law: an assertive or a yielding class per agent, likelier assertive
on the law's priority side, the major road or a straight route, ``resp_env.gamma_laws``). Arrivals draw their
gamma from the scene they enter.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from resp_env.gamma_laws import (
    CorridorBimodalLaw,
    PriorityRoadLaw,
    sample_corridor_bimodal,
    sample_priority_road,
)

GAMMA_KINDS = ("fixed", "uniform", "corridor_bimodal", "priority_road")
GAMMA_RESAMPLE = ("episode", "step")


class GammaSampler(eqx.Module):
    """Distribution of gamma and how often it is redrawn (all static)."""

    kind: str = eqx.field(static=True, default="fixed")
    resample: str = eqx.field(static=True, default="episode")
    value: float = eqx.field(static=True, default=0.5)
    low: float = eqx.field(static=True, default=0.1)
    high: float = eqx.field(static=True, default=1.0)
    law: CorridorBimodalLaw = eqx.field(static=True, default=CorridorBimodalLaw())
    priority_law: PriorityRoadLaw = eqx.field(static=True, default=PriorityRoadLaw())

    def __check_init__(self):
        if self.kind not in GAMMA_KINDS:
            raise ValueError(f"unknown gamma sampler kind {self.kind!r}; choose one of {', '.join(GAMMA_KINDS)}")
        if self.resample not in GAMMA_RESAMPLE:
            raise ValueError(f"unknown gamma resample {self.resample!r}; choose one of {', '.join(GAMMA_RESAMPLE)}")
        if self.kind == "uniform" and not self.low <= self.high:
            raise ValueError(f"uniform gamma needs low <= high, got ({self.low}, {self.high})")

    def sample(self, key: jax.Array, states: Float[Array, "N 4"], present: Bool[Array, "N"],
               route: Float[Array, "N W 2"] | None = None) -> Float[Array, "N"]:
        """Gamma ``(N,)`` for one scene; absent slots get ``value`` (they are inert in the filter anyway). ``route``:
        the agents' routes (the ``priority_road`` law on its ``"route"`` basis reads them)."""
        n = states.shape[0]
        dtype = states.dtype
        if self.kind == "fixed":
            gamma = jnp.full((n,), self.value, dtype)
        elif self.kind == "uniform":
            gamma = jax.random.uniform(key, (n,), dtype, minval=self.low, maxval=self.high)
        elif self.kind == "priority_road":
            gamma, _ = sample_priority_road(key, states, self.priority_law, route)
        else:
            gamma, _ = sample_corridor_bimodal(key, states, self.law)
        return jnp.where(present, gamma, jnp.asarray(self.value, dtype))
