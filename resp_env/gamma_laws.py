"""Ground-truth responsibility laws p(gamma | s) used to make synthetic data with known gamma.

``corridor_bimodal``: the synthetic experiment's law (paper, Sec. "Synthetic Dataset"). For two agents with
relative x-distance ``dx = |px_1 - px_2|``:

    skew(dx) = skew_near + (skew_far - skew_near) * clip(dx / dx_far, 0, 1)
    gamma_1 ~ 0.5 N(0.5 + skew(dx), sigma^2) + 0.5 N(0.5 - skew(dx), sigma^2)
    gamma_2 = 1 - gamma_1

With the defaults the modes are near [0.65, 0.35] / [0.35, 0.65] when the agents are close and reach
[0.8, 0.2] / [0.2, 0.8] at ``dx >= dx_far``: 50% of scenes in each mode, more skewed as dx grows. The density of
gamma_1 is available in closed form (``corridor_bimodal_density``) so estimates can be scored against it.

``priority_road``: the synthetic intersection's law (ground truth for "who yields", issue 34). Each agent is on
the law's priority side or not, by its ``basis``: ``"road"`` (default), the road along the x axis is the major
road, and an agent whose velocity at entry is closer to the x axis than to the y axis (``|vx| >= |vy|``) is on
it; ``"route"``, an agent whose route goes straight is (``on_straight_route``: turning traffic gives way, the
rule of the road for left turns). Each agent draws its class once, independently:

    assertive with probability p_major (0.8) on the priority side, 1 - p_minor (0.2) off it
    gamma ~ log-uniform [assertive_low, assertive_high] = [10, 30]   if assertive
    gamma ~ log-uniform [yielding_low, yielding_high]   = [0.3, 1]   otherwise

so an assertive and a yielding agent are 10-100x apart (the gamma ratio at which the conflict-point order key lets
gamma outweigh an arrival advantage of more than a second), and within a class gamma carries no information. The
side is in the scene, the class is not: a predictor that knows only the side ranks a random priority / non-priority
pair's true gammas with AUC ``p_major p_minor + (1 - p_major p_minor - (1 - p_major)(1 - p_minor)) / 2`` (0.80 at
the defaults; ``priority_road_road_auc``); beyond that, gamma shows only in behaviour. Which side an agent is on
must be visible to the model for that bound to be reachable: the ``"road"`` basis is an absolute direction, which
an ego-frame model (``resp_env.features``) does not see at a symmetric crossing; the ``"route"`` basis is the
shape of the path ahead, which it does.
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


PRIORITY_BASES = ("road", "route")
STRAIGHT_ROUTE_DEG = 30.0  # a route whose net heading change is below this goes straight


class PriorityRoadLaw(eqx.Module):
    """The ``priority_road`` law's settings (module docstring); all static."""

    p_major: float = eqx.field(static=True, default=0.8)
    p_minor: float = eqx.field(static=True, default=0.8)
    assertive: tuple[float, float] = eqx.field(static=True, default=(10.0, 30.0))
    yielding: tuple[float, float] = eqx.field(static=True, default=(0.3, 1.0))
    basis: str = eqx.field(static=True, default="road")

    def __check_init__(self):
        if self.basis not in PRIORITY_BASES:
            raise ValueError(f"unknown priority basis {self.basis!r}; choose one of {', '.join(PRIORITY_BASES)}")
        if not (0.0 <= self.p_major <= 1.0 and 0.0 <= self.p_minor <= 1.0):
            raise ValueError(f"p_major and p_minor are probabilities, got {self.p_major}, {self.p_minor}")
        for name, (low, high) in (("assertive", self.assertive), ("yielding", self.yielding)):
            if not 0.0 < low <= high:
                raise ValueError(f"{name} gamma range must satisfy 0 < low <= high, got ({low}, {high})")
        if self.yielding[1] > self.assertive[0]:
            raise ValueError(f"the yielding range {self.yielding} must lie below the assertive range {self.assertive}")


def on_major_road(states: Float[Array, "... N 4"]) -> Array:
    """``(..., N)`` bool: the agent moves closer to the x axis than to the y axis (``|vx| >= |vy|``)."""
    return jnp.abs(states[..., 2]) >= jnp.abs(states[..., 3])


def on_straight_route(route: Float[Array, "... N W 2"]) -> Array:
    """``(..., N)`` bool: the route's net heading change, from its first segment (entry) to the chord from its second
    waypoint to its last, is below ``STRAIGHT_ROUTE_DEG`` (repeated end points, the padding of shorter routes, do
    not matter)."""
    entry = route[..., 1, :] - route[..., 0, :]
    rest = route[..., -1, :] - route[..., 1, :]
    cos = jnp.sum(entry * rest, -1) / jnp.maximum(jnp.linalg.norm(entry, axis=-1) * jnp.linalg.norm(rest, axis=-1), 1e-9)
    return cos >= jnp.cos(jnp.radians(STRAIGHT_ROUTE_DEG))


def on_priority_side(states: Float[Array, "... N 4"], route: Float[Array, "... N W 2"] | None,
                     law: PriorityRoadLaw = PriorityRoadLaw()) -> Array:
    """``(..., N)`` bool: on the law's priority side (``law.basis``: the major road, or a straight route)."""
    if law.basis == "road":
        return on_major_road(states)
    if route is None:
        raise ValueError("the priority_road law on the 'route' basis needs the agents' routes")
    return on_straight_route(route)


def sample_priority_road(
    key: jax.Array, states: Float[Array, "N 4"], law: PriorityRoadLaw = PriorityRoadLaw(),
    route: Float[Array, "N W 2"] | None = None,
) -> tuple[Float[Array, "N"], Array]:
    """Draw every slot's gamma from the ``priority_road`` law; returns ``(gamma (N,), assertive (N,) bool)``.
    ``route`` is needed on the ``"route"`` basis."""
    n = states.shape[0]
    k_class, k_value = jax.random.split(key)
    priority = on_priority_side(states, route, law)
    p_assertive = jnp.where(priority, law.p_major, 1.0 - law.p_minor)
    assertive = jax.random.uniform(k_class, (n,)) < p_assertive
    low = jnp.where(assertive, law.assertive[0], law.yielding[0])
    high = jnp.where(assertive, law.assertive[1], law.yielding[1])
    u = jax.random.uniform(k_value, (n,), states.dtype)
    gamma = jnp.exp(jnp.log(low) + u * (jnp.log(high) - jnp.log(low)))
    return gamma.astype(states.dtype), assertive


def priority_road_road_auc(law: PriorityRoadLaw = PriorityRoadLaw()) -> float:
    """AUC with which "the major-road agent has the higher gamma" ranks a major-minor pair's true gammas (ties,
    i.e. both of one class, count 1/2): the most a scene-only predictor that sees the road can reach."""
    right = law.p_major * law.p_minor
    wrong = (1.0 - law.p_major) * (1.0 - law.p_minor)
    return right + (1.0 - right - wrong) / 2.0
