"""The responsibility CVAE objective (the paper's Problem 3) with a KL-weight (beta) annealing schedule.

    loss = E_batch[ beta(step) * KL(q(z | s, u) || p(z | s)) - log N(u | proj(u_des; s, g(z)), sigma^2 I) ],
    z ~ q(z | s, u) (one reparameterised draw per scene)

Any ``agents.model.ResponsibilityModel`` (``reconstruct(key, sample, free_nats) -> (u_hat (N, 2), gamma (N,), kl ())``
and ``sigma()``) works with ``make_elbo_loss``; the result has the generic loss signature of ``training.train``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from resp_env.sample import SceneSample

SCHEDULES = ("constant", "linear", "sigmoid")
LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass(frozen=True)
class KLSchedule:
    """KL weight beta as a function of the optimisation step.

    - ``constant``: ``beta_max``.
    - ``linear``: 0 until ``start``, then linear up to ``beta_max`` at ``start + length`` (steps).
    - ``sigmoid``: ``beta_max * sigmoid((step - start) / length)`` (Trajectron++'s form with center ``start`` and
      width ``length``).
    """

    kind: str = "linear"
    beta_max: float = 1.0
    start: int = 0
    length: int = 1000

    def __post_init__(self) -> None:
        if self.kind not in SCHEDULES:
            raise ValueError(f"KL schedule must be one of {', '.join(SCHEDULES)}; got {self.kind!r}")
        if self.beta_max < 0:
            raise ValueError(f"beta_max must be >= 0; got {self.beta_max}")
        if self.start < 0 or self.length < 1:
            raise ValueError(f"KL schedule needs start >= 0 and length >= 1; got {self.start}, {self.length}")

    def weight(self, step: Array | int) -> Float[Array, ""]:
        step = jnp.asarray(step, jnp.float32)
        if self.kind == "constant":
            return jnp.asarray(self.beta_max, jnp.float32)
        if self.kind == "linear":
            return self.beta_max * jnp.clip((step - self.start) / self.length, 0.0, 1.0)
        return self.beta_max * jax.nn.sigmoid((step - self.start) / self.length)


def gaussian_nll(
    u: Float[Array, "N 2"], u_hat: Float[Array, "N 2"], sigma: Float[Array, "N 2"], present: Bool[Array, "N"]
) -> Float[Array, ""]:
    """``-log N(u | u_hat, diag(sigma^2))`` summed over present agents and both axes (nats)."""
    z = (u - u_hat) / sigma
    per = 0.5 * z**2 + jnp.log(sigma) + 0.5 * LOG_2PI
    return jnp.sum(jnp.where(present[:, None], per, 0.0))


LossFn = Callable[[object, SceneSample, jax.Array, Array], tuple[Array, dict[str, Array]]]


def make_elbo_loss(schedule: KLSchedule = KLSchedule(), free_nats: float = 0.0) -> LossFn:
    """``loss_fn(model, batch, key, step) -> (loss (), aux)`` with aux ``nll``, ``kl``, ``beta``, ``mse``.
    ``free_nats`` floors each KL term of the model (per agent for the transformer; AgentFormer uses 2.0)."""

    def loss_fn(model, batch: SceneSample, key: jax.Array, step: Array):
        batch_size = batch.states.shape[0]
        keys = jax.random.split(key, batch_size)
        u_hat, _, kl = jax.vmap(lambda k, s: model.reconstruct(k, s, free_nats))(keys, batch)
        sigma = model.sigma()
        nll = jax.vmap(gaussian_nll, in_axes=(0, 0, None, 0))(batch.u, u_hat, sigma, batch.present)
        beta = schedule.weight(step)
        mask = batch.present[..., None]
        mse = jnp.sum(jnp.where(mask, (batch.u - u_hat) ** 2, 0.0)) / jnp.maximum(2 * jnp.sum(batch.present), 1)
        loss = jnp.mean(nll) + beta * jnp.mean(kl)
        return loss, {"nll": jnp.mean(nll), "kl": jnp.mean(kl), "beta": beta, "mse": mse}

    return loss_fn


# ---------------------------------------------------------------------------------------------------------------
# multi-step rollout loss (additive to the ELBO)
DISPLACEMENT_EPS = 1e-3  # m: keeps the gradient of the Euclidean distance finite at an exact fit

RolloutFn = Callable[[object, SceneSample, jax.Array], Array]


def masked_displacement(
    positions: Float[Array, "H N 2"], future: Float[Array, "H N 2"], mask: Bool[Array, "H N"]
) -> tuple[Float[Array, ""], Float[Array, ""]]:
    """Sum of Euclidean displacements over the masked (step, agent) pairs and their count: ``(sum (), count ())``."""
    sq = jnp.sum((positions - future) ** 2, axis=-1)
    dist = jnp.sqrt(jnp.where(mask, sq, 0.0) + DISPLACEMENT_EPS**2)
    return jnp.sum(jnp.where(mask, dist, 0.0)), jnp.sum(mask).astype(dist.dtype)


def with_rollout_loss(base: LossFn, rollout: RolloutFn, weight: float, horizon: int) -> LossFn:
    """``base`` plus ``weight`` times the average displacement (m) of a ``horizon``-step rollout against the
    ground-truth future.

    ``rollout(model, sample, key) -> positions (horizon, N, 2)`` rolls ONE scene forward in its ego frame (the
    frame of ``sample.future``); the displacement counts agents present at T over the steps where
    ``sample.future_mask`` holds, pooled over the batch. Adds ``rollout_ade`` to the aux terms.
    """
    if weight < 0:
        raise ValueError(f"rollout loss weight must be >= 0; got {weight}")
    if horizon < 1:
        raise ValueError(f"rollout horizon must be >= 1; got {horizon}")

    def loss_fn(model, batch: SceneSample, key: jax.Array, step: Array):
        base_key, rollout_key = jax.random.split(key)
        loss, aux = base(model, batch, base_key, step)
        if batch.future.shape[1] < horizon:
            raise ValueError(f"rollout horizon {horizon} exceeds the samples' future of {batch.future.shape[1]} steps")
        keys = jax.random.split(rollout_key, batch.states.shape[0])
        positions = jax.vmap(lambda s, k: rollout(model, s, k))(batch, keys)
        mask = batch.future_mask[:, :horizon] & batch.present[:, None, :]
        total, count = jax.vmap(masked_displacement)(positions, batch.future[:, :horizon], mask)
        ade = jnp.sum(total) / jnp.maximum(jnp.sum(count), 1.0)
        return loss + weight * ade, {**aux, "rollout_ade": ade}

    return loss_fn
