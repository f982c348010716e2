"""Pairwise control barrier function rows for double integrators (the paper's G and h).

Choice (the paper leaves the CBF for double integrators open). For each unordered pair i < j, with
``dp = p_i - p_j``, ``dv = v_i - v_j`` and safety radius ``r_ij = radius_i + radius_j + margin``:

    b   = |dp|^2 - r_ij^2                               (safe set b >= 0)
    bd  = 2 dp.dv
    bdd = 2 |dv|^2 + 2 dp.(u_i - u_j)

and the high-order CBF condition (relative degree 2, gains ``a1, a2 > 0``)

    bdd + (a1 + a2) bd + a1 a2 b >= -eps.

It is affine in ``(u_i, u_j)``. We divide the row by ``2 |dp|`` so the solver sees unit-norm coefficients:

    n_ij = dp / |dp|,     g_ij^(i) = n_ij,   g_ij^(j) = -n_ij,
    h_ij = (2 |dv|^2 + 2 (a1 + a2) dp.dv + a1 a2 b) / (2 |dp|),

so that ``G u + h >= -eps`` row by row, and the slack ``eps`` is measured in m/s^2 along the line of centres.
Assumptions: ``b >= 0`` and ``bd + a1 b >= 0`` at the start (then the set is forward invariant in continuous
time); with a zero-order hold at ``dt`` the guarantee is approximate, which the radius ``margin`` absorbs
(default 0.05 m: without it the closed-loop tests at dt = 0.1 s graze r_ij by ~1e-4 m). Default gains
``a1 = a2 = 1`` (1/s): both poles of the distance dynamics at -1.
Recorded states that violate it are absorbed by the slack. ``|dp|`` is floored at ``min_distance`` so coincident
agents give finite rows.

Absent (padded) agents make their pairs inert: ``G = 0`` and ``h = inert_h > 0`` (never ``inf``, which turns
interior-point solvers to NaN), so they cannot bind and cannot change the solution of present agents.
"""

from __future__ import annotations

from functools import lru_cache

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float


class CBFParams(eqx.Module):
    """Gains and geometry of the pairwise high-order CBF (all static floats)."""

    a1: float = eqx.field(static=True, default=1.0)
    a2: float = eqx.field(static=True, default=1.0)
    margin: float = eqx.field(static=True, default=0.05)
    min_distance: float = eqx.field(static=True, default=1e-3)
    inert_h: float = eqx.field(static=True, default=1.0)


class PairRows(eqx.Module):
    """The C(N,2) pair constraints in structured form (pairs in the paper's order (1,2), (1,3), ..., (N-1,N)).

    Row p couples agents ``i = pair_i[p]`` and ``j = pair_j[p]`` as ``normal[p].u_i - normal[p].u_j + h[p] >= -eps``.

    Shapes (P = N (N - 1) / 2): ``normal (..., P, 2)``, ``h (..., P)``, ``b (..., P)`` (barrier value, m^2),
    ``distance (..., P)`` (centre distance minus r_ij, m), ``present (..., P)`` (both agents present).
    """

    normal: Float[Array, "... P 2"]
    h: Float[Array, "... P"]
    b: Float[Array, "... P"]
    distance: Float[Array, "... P"]
    present: Bool[Array, "... P"]


@lru_cache(maxsize=None)
def pair_indices(n_agents: int) -> tuple[np.ndarray, np.ndarray]:
    """Static ``(i, j)`` index arrays of the unordered pairs i < j, in the paper's row order."""
    i, j = np.triu_indices(n_agents, k=1)
    return i.astype(np.int32), j.astype(np.int32)


def pair_rows(
    states: Float[Array, "... N 4"],
    radii: Float[Array, "... N"],
    present: Bool[Array, "... N"],
    params: CBFParams = CBFParams(),
) -> PairRows:
    """Normalised HOCBF rows for every pair; broadcasts over leading batch axes."""
    n_agents = states.shape[-2]
    ii, jj = pair_indices(n_agents)
    dp = states[..., ii, :2] - states[..., jj, :2]
    dv = states[..., ii, 2:] - states[..., jj, 2:]
    r = radii[..., ii] + radii[..., jj] + params.margin
    dist_sq = jnp.sum(dp**2, axis=-1)
    dist = jnp.sqrt(jnp.maximum(dist_sq, params.min_distance**2))
    b = dist_sq - r**2
    bd = 2.0 * jnp.sum(dp * dv, axis=-1)
    drift = 2.0 * jnp.sum(dv**2, axis=-1) + (params.a1 + params.a2) * bd + params.a1 * params.a2 * b
    pair_present = present[..., ii] & present[..., jj]
    normal = jnp.where(pair_present[..., None], dp / dist[..., None], 0.0)
    h = jnp.where(pair_present, drift / (2.0 * dist), params.inert_h)
    # sqrt only of positive values: coincident (e.g. padded) agents would otherwise give an infinite derivative
    # and NaN gradients through min_distance.
    distance = jnp.where(dist_sq > 0, jnp.sqrt(jnp.where(dist_sq > 0, dist_sq, 1.0)), 0.0) - r
    return PairRows(normal=normal, h=h, b=b, distance=distance, present=pair_present)


def dense_constraint_matrix(rows: PairRows) -> Float[Array, "... P 2N"]:
    """The paper's dense ``G`` (C(N,2) x 2N): row p holds ``n_p`` in agent i's columns and ``-n_p`` in agent j's."""
    n_pairs = rows.h.shape[-1]
    n_agents = int(round((1 + np.sqrt(1 + 8 * n_pairs)) / 2))
    ii, jj = pair_indices(n_agents)
    sel_i = np.zeros((n_pairs, n_agents), np.float32)
    sel_j = np.zeros((n_pairs, n_agents), np.float32)
    sel_i[np.arange(n_pairs), ii] = 1.0
    sel_j[np.arange(n_pairs), jj] = 1.0
    sel = jnp.asarray(sel_i - sel_j, dtype=rows.normal.dtype)  # (P, N)
    g = sel[..., :, :, None] * rows.normal[..., :, None, :]  # (..., P, N, 2)
    return g.reshape(*g.shape[:-2], n_agents * 2)
