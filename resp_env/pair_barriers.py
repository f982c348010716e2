"""Pair bookkeeping, the row normalisation and the braking-distance barrier, shared by ``resp_env.cbf`` (every kind's rows) and
``resp_env.conflict_point`` (its backstop), in a module of their own so that neither imports the other's
dispatcher (``pair_rows`` dispatches to the conflict-point rows). ``params`` is a ``resp_env.cbf_params.CBFParams``."""

from __future__ import annotations

from functools import lru_cache
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from resp_env.cbf_params import CBFParams


@lru_cache(maxsize=None)
def pair_indices(n_agents: int) -> tuple[np.ndarray, np.ndarray]:
    """Static ``(i, j)`` index arrays of the unordered pairs i < j, in the paper's row order."""
    i, j = np.triu_indices(n_agents, k=1)
    return i.astype(np.int32), j.astype(np.int32)


@lru_cache(maxsize=None)
def pair_incidence(n_agents: int) -> np.ndarray:
    """``(2, P, N)`` 0/1: ``[0, p, pair_i[p]] = 1`` and ``[1, p, pair_j[p]] = 1`` (which agent each coefficient
    belongs to; matmuls with it replace scatters)."""
    ii, jj = pair_indices(n_agents)
    out = np.zeros((2, len(ii), n_agents), np.float32)
    out[0, np.arange(len(ii)), ii] = 1.0
    out[1, np.arange(len(ii)), jj] = 1.0
    return out


def pair_incidence_of(ii, jj, n_agents: int, dtype) -> Array:
    """``(2, P, N)`` incidence of row slots ``(ii, jj)``: the static ``pair_incidence`` for the full pair list
    (NumPy index arrays), one-hot rows for run-time (pruned) slots."""
    if isinstance(ii, np.ndarray):
        return jnp.asarray(pair_incidence(n_agents), dtype)
    return jnp.stack([jax.nn.one_hot(ii, n_agents, dtype=dtype), jax.nn.one_hot(jj, n_agents, dtype=dtype)])


def _braking_barrier(range_rate: Array, gap: Array, params: CBFParams) -> Array:
    """``h_q = sqrt(4 a g + c0^2) - c0 + Ddot`` (``g = max(D - r, 0)``, ``a = brake_accel``, ``c0 =
    brake_speed_floor``): at most the exact ``sqrt(4 a g) + Ddot``, so ``h_q >= 0`` still means the pair can stop
    closing before contact with a relative deceleration ``2 a``."""
    c0 = params.brake_speed_floor
    return jnp.sqrt(4.0 * params.brake_accel * jnp.maximum(gap, 0.0) + c0**2) - c0 + range_rate


def _braking_rows(dp, dv, r, dist, params: CBFParams):
    """Rows of the braking-distance barrier (``"braking"``, docs/filter.md): ``hdot + alpha h >= -eps`` with
    ``hdot = n.da + (|dv|^2 - Ddot^2) / D + 2 a Ddot / sqrt(4 a g + c0^2)`` (the last term 0 inside contact),
    ``n = dp / D`` (already unit norm). On ``h = 0`` the row holds with ``n.da = 2 a``, i.e. each agent of the
    pair accelerating ``a`` apart, which the box allows when ``a <= u_max``."""
    gap = dist - r
    range_rate = jnp.sum(dp * dv, axis=-1) / dist
    root = jnp.sqrt(4.0 * params.brake_accel * jnp.maximum(gap, 0.0) + params.brake_speed_floor**2)
    h = _braking_barrier(range_rate, gap, params)
    tangential = (jnp.sum(dv**2, axis=-1) - range_rate**2) / dist
    shrink = jnp.where(gap > 0.0, 2.0 * params.brake_accel * range_rate / root, 0.0)
    return dp / dist[..., None], tangential + shrink + params.alpha * h


def normalise_coefficients(
    coef_i: Float[Array, "... P 2"], coef_j: Float[Array, "... P 2"], h: Float[Array, "... P"], floor: float
) -> tuple[Array, Array, Array]:
    """``(coef_i, coef_j, h) / s`` with ``s = sqrt((|coef_i|^2 + |coef_j|^2) / 2)`` floored at ``floor``: the
    row convention ``|coef_i|^2 + |coef_j|^2 = 2`` (a positive scale changes no constraint, only the slack's units)."""
    scale = jnp.sqrt(jnp.maximum((jnp.sum(coef_i**2, axis=-1) + jnp.sum(coef_j**2, axis=-1)) / 2.0, floor**2))
    return coef_i / scale[..., None], coef_j / scale[..., None], h / scale
