"""Agent priorities (a value of time): who should go first when agents differ (an ambulance, a late bus).

Law (``PriorityLaw``): each agent draws its priority once, when it enters (at ``reset`` for the initial agents,
on arrival for later ones), independently of everything else:

    priority = urgent_value   with probability urgent_fraction,
               1              otherwise.

The default is 20% urgent agents at 4x. The priority is visible in the agent's own observation row and in its
neighbours' rows (``resp_env.observation``), and ``RewardWeights.priority_weighted`` weighs each agent's reward by
it (``resp_env.rewards``). Without a law (``EnvParams.priority=None``) every agent has priority 1, so the
observation keeps its layout and the rewards are unchanged.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

NO_PRIORITY = 1.0
"""The priority of every agent when the env has no law."""
PRIORITY_STREAM = 0x9E1
"""Priorities draw from ``fold_in(key, PRIORITY_STREAM)``, so adding a law leaves every other draw of an
episode (scene, gamma, arrivals) as it was."""


class PriorityLaw(eqx.Module):
    """The two-class priority law of the module docstring (static: part of the env's configuration)."""

    urgent_fraction: float = eqx.field(static=True, default=0.2)
    urgent_value: float = eqx.field(static=True, default=4.0)

    def __check_init__(self):
        if not 0.0 <= self.urgent_fraction <= 1.0:
            raise ValueError(f"urgent_fraction must be in [0, 1], got {self.urgent_fraction}")
        if not self.urgent_value > 0:
            raise ValueError(f"urgent_value must be > 0, got {self.urgent_value}")

    @property
    def bounds(self) -> tuple[float, float]:
        """The interval holding every priority the law draws."""
        return min(NO_PRIORITY, self.urgent_value), max(NO_PRIORITY, self.urgent_value)

    def sample(self, key: jax.Array, n: int, dtype=jnp.float32) -> Float[Array, "N"]:
        """Priorities ``(n,)`` of ``n`` entering agents."""
        urgent = jax.random.uniform(jax.random.fold_in(key, PRIORITY_STREAM), (n,)) < self.urgent_fraction
        return jnp.where(urgent, self.urgent_value, NO_PRIORITY).astype(dtype)


def draw_priorities(law: PriorityLaw | None, key: jax.Array, n: int, dtype=jnp.float32) -> Float[Array, "N"]:
    """``law.sample`` or, without a law, ``NO_PRIORITY`` for all ``n`` agents."""
    if law is None:
        return jnp.full((n,), NO_PRIORITY, dtype)
    return law.sample(key, n, dtype)


def priority_bounds(law: PriorityLaw | None) -> tuple[float, float]:
    """Bounds of the observation's priority column: ``[0, max priority]`` (0 is what empty slots observe)."""
    hi = NO_PRIORITY if law is None else law.bounds[1]
    return 0.0, float(hi)
