"""Ground-truth responsibility laws p(gamma | s) used to make synthetic data with known gamma.

``corridor_bimodal``: the synthetic experiment's law (paper, Sec. "Synthetic Dataset"). For two agents with
relative x-distance ``dx = |px_1 - px_2|``:

    skew(dx) = skew_near + (skew_far - skew_near) * clip(dx / dx_far, 0, 1)
    gamma_1 ~ 0.5 N(0.5 + skew(dx), sigma^2) + 0.5 N(0.5 - skew(dx), sigma^2)
    gamma_2 = 1 - gamma_1

With the defaults the modes are near [0.65, 0.35] / [0.35, 0.65] when the agents are close and reach
[0.8, 0.2] / [0.2, 0.8] at ``dx >= dx_far``: 50% of scenes in each mode, more skewed as dx grows. The density of
gamma_1 is available in closed form (``corridor_bimodal_density``) so estimates can be scored against it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


class CorridorBimodalLaw(eqx.Module):
    skew_near: float = eqx.field(static=True, default=0.15)
    skew_far: float = eqx.field(static=True, default=0.30)
    dx_far: float = eqx.field(static=True, default=16.0)
    sigma: float = eqx.field(static=True, default=0.05)

    def skew(self, dx: Float[Array, "..."]) -> Float[Array, "..."]:
        frac = jnp.clip(jnp.abs(dx) / self.dx_far, 0.0, 1.0)
        return self.skew_near + (self.skew_far - self.skew_near) * frac

    def mode_means(self, dx: Float[Array, "..."]) -> Float[Array, "... 2"]:
        """Means of gamma_1 in the two modes: ``[0.5 + skew, 0.5 - skew]``."""
        s = self.skew(dx)
        return jnp.stack([0.5 + s, 0.5 - s], axis=-1)


def corridor_relative_x(states: Float[Array, "... N 4"]) -> Float[Array, "..."]:
    """The law's conditioning variable: ``|px_1 - px_2|`` of the first two slots."""
    return jnp.abs(states[..., 0, 0] - states[..., 1, 0])


def sample_corridor_bimodal(
    key: jax.Array, states: Float[Array, "N 4"], law: CorridorBimodalLaw = CorridorBimodalLaw()
) -> tuple[Float[Array, "N"], Array]:
    """Draw gamma for one corridor scene; returns ``(gamma (N,), mode ())`` with mode 0 = agent 1 less responsible.

    Slots beyond the first two (k-agent corridors) draw gamma_1-like values from the same law, alternating modes.
    """
    n = states.shape[0]
    k_mode, k_noise = jax.random.split(key)
    mode = jax.random.bernoulli(k_mode).astype(jnp.int32)
    means = law.mode_means(corridor_relative_x(states))
    g1 = means[mode] + law.sigma * jax.random.normal(k_noise, (), states.dtype)
    alternating = jnp.where(jnp.arange(n) % 2 == 0, g1, 1.0 - g1)
    return alternating.astype(states.dtype), mode


def corridor_bimodal_density(
    gamma1: Float[Array, "..."], dx: Float[Array, "..."], law: CorridorBimodalLaw = CorridorBimodalLaw()
) -> Float[Array, "..."]:
    """True density p(gamma_1 | dx) (broadcasts)."""
    means = law.mode_means(dx)
    z = (gamma1[..., None] - means) / law.sigma
    return jnp.mean(jnp.exp(-0.5 * z**2) / (law.sigma * jnp.sqrt(2 * jnp.pi)), axis=-1)
