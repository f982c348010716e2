"""Output activations that turn a model's raw per-agent scores into responsibilities gamma (Table I ablation).

Every activation respects the convexity floor of the filter: agent i's Hessian block is ``2 (gamma_i + beta1) I``,
so the QP is convex only for ``gamma_i > -beta1``. The floor is ``-beta1 + margin``. ``none`` and ``tanh`` can go
below it; they are floored here by a smooth softplus so the model keeps gradient (the filter additionally clamps
hard and reports it, see ``resp_env.filter``). Absent agents get gamma = 1 (any positive value is inert).

Shapes: ``raw (..., N)``, ``present (..., N)`` -> ``gamma (..., N)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from resp_env.names import ACTIVATIONS  # the one spelling of the names
ABSENT_GAMMA = 1.0


def convexity_floor(beta1: float, margin: float) -> float:
    """Smallest gamma the filter accepts: ``-beta1 + margin``."""
    return -beta1 + margin


def _soft_floor(x: Array, floor: float, sharpness: float = 20.0) -> Array:
    """``max(x, floor)`` smoothed: equal to x well above the floor, never below it."""
    return floor + jax.nn.softplus(sharpness * (x - floor)) / sharpness


def apply_activation(
    name: str,
    raw: Float[Array, "... N"],
    present: Bool[Array, "... N"],
    beta1: float,
    margin: float,
) -> Float[Array, "... N"]:
    """Map raw scores to gamma.

    - ``none``: identity (softly floored at the convexity floor).
    - ``softmax``: softmax over present agents (sums to 1 over them, as in prior work).
    - ``clip0``: ``max(raw, 0)``.
    - ``clip_neg_beta``: ``max(raw, -beta1 + margin)``.
    - ``tanh``: ``tanh(raw)`` in (-1, 1), softly floored.
    - ``exp``: ``exp(12 tanh(raw / 12))`` (raw ~ log gamma, softly bounded in (-12, 12)), above the floor. The unconstrained
      multiplier ``gamma / (gamma + beta1)`` is then ``sigmoid(raw - log beta1)``: equal steps in raw move it
      equally on the logit scale, so an optimiser that starts near ``u = u_des`` (gamma ~ 20) reaches gamma ~ 1
      in far fewer Adam steps than with ``none`` (docs/measured.md).
    """
    floor = convexity_floor(beta1, margin)
    if name == "none":
        gamma = _soft_floor(raw, floor)
    elif name == "softmax":
        logits = jnp.where(present, raw, -jnp.inf)
        gamma = jax.nn.softmax(logits, axis=-1, where=present)
    elif name == "clip0":
        gamma = jnp.maximum(raw, 0.0)
    elif name == "clip_neg_beta":
        gamma = jnp.maximum(raw, floor)
    elif name == "tanh":
        gamma = _soft_floor(jnp.tanh(raw), floor)
    elif name == "exp":
        # A soft bound |log gamma| < 12: a hard clip has zero gradient, and a model that wants u = u_des
        # pushes log gamma into it and stays there (all gammas equal: no allocation left to learn).
        gamma = jnp.exp(12.0 * jnp.tanh(raw / 12.0))
    else:
        raise ValueError(f"unknown gamma activation {name!r}; choose one of {', '.join(ACTIVATIONS)}")
    return jnp.where(present, gamma, ABSENT_GAMMA)
