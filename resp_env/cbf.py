"""Pairwise control barrier function rows for double integrators (the paper's G and h), in several families.

The filter's general row couples each agent's own control: for each unordered pair i < j, ONE row

    c_i . u_i + c_j . u_j + h >= -eps,      |c_i|^2 + |c_j|^2 = 2,

(``PairRows.coef_i``, ``PairRows.coef_j``; the normalisation keeps the slack ``eps`` in the same units, and the
solver's scaling the same, for every kind). The families below are all *difference rows*, affine in the relative
control ``u_i - u_j`` with a unit-norm normal ``n``: ``c_i = n``, ``c_j = -n`` (``difference_rows``), i.e.

    n_p . (u_i - u_j) + h_p >= -eps,      |n_p| = 1,

with the slack in m/s^2 along ``n_p``. Notation: ``dp = p_i - p_j``, ``dv = v_i - v_j``,
``da = u_i - u_j``, ``D = |dp|``, safety radius ``r_ij = radius_i + radius_j + margin``. The family is chosen by
``CBFParams.kind``:

``"distance"`` (default; the synthetic corridor and the demo use it). High-order CBF on ``b = D^2 - r^2``:

    bd  = 2 dp.dv,   bdd = 2 |dv|^2 + 2 dp.da,     bdd + (a1 + a2) bd + a1 a2 b >= -eps,

divided by ``2 D``: ``n = dp / D``, ``h = (2 |dv|^2 + 2 (a1 + a2) dp.dv + a1 a2 b) / (2 D)``. It needs
``b >= 0`` and ``bd + a1 b >= 0`` at the start; with a zero-order hold at ``dt`` the guarantee is approximate,
which the radius ``margin`` absorbs. It binds only when a pair is already close (how rarely on recorded traffic:
docs/filter.md, "CBF kinds"), which makes gamma a per-agent gain on u_des rather than a responsibility.

``"collision_cone"`` (C3BF family). With ``s = sqrt(D^2 - r^2)`` the pair is safe while its relative velocity
points outside the cone of half-angle ``asin(r / D)`` around ``-dp``:

    h = dp.dv + V s,    V = |dv|,     condition  hdot + alpha h >= -eps,
    hdot = |dv|^2 + dp.da + (dv.da / V) s + V (dp.dv) / s,

relative degree one, affine in ``da`` with coefficient ``c = dp + (s / V) dv``; the row is divided by ``|c|``.
Finite rows everywhere (documented regularisations, both exact CBFs of the regularised ``h``):

- ``V -> 0``: ``V`` is replaced by ``V_q = sqrt(V^2 + v0^2) - v0`` (``v0 = cone_speed_floor``) and ``s / V`` by
  ``s / sqrt(V^2 + v0^2)``, i.e. the row of ``h_q = dp.dv + V_q s``. ``h_q <= h``, so ``h_q >= 0`` still implies
  safety (conservative), and at ``dv = 0`` the row reads ``dp.da + ... >= 0``: a pair at rest relative to
  each other may not start closing.
- ``D <= r`` (already overlapping, e.g. recorded states): ``s = sqrt(max(D^2 - r^2, 0) + s0^2)``
  (``s0 = cone_distance_floor``), with ``ds/dt = dp.dv / s`` outside and 0 inside; inside, the row is that of
  ``h = dp.dv + V_q s0`` (overlapping pairs count as closing while ``dp.dv < -V_q s0``). ``|c| >= D - s V_q / sqrt(V^2 + v0^2) > 0`` for
  ``D > 0``; ``D`` and ``|c|`` are floored at ``min_distance`` (coincident agents).

It fires for pairs whose relative velocity points at each other at any distance (how often on recorded
traffic: docs/filter.md), which is exactly the situation in which somebody must yield.

``"collision_cone_horizon"``: the cone rows with far-future conflicts relaxed. The constant-velocity time at
which the discs would first touch, ``t_c = s^2 / (-dp.dv + sqrt((dp.dv)^2 - V^2 s^2))`` (the smaller root of
``|dp + dv t| = r``, written without cancellation), is regularised as ``t_c = s^2 / (max(0, -dp.dv) +
sqrt(max(0, (dp.dv)^2 - V^2 s^2) + (v0 s0)^2))``: exact for pairs inside the cone, ``s / V`` on its boundary,
large for pairs that are separating or closing slowly. With ``q = max(0, t_c - tau) / horizon_width``, ``h`` gains
``horizon_relax * q^2 / (1 + q^2)`` (m/s^2; C^1 at ``t_c = tau``, ``tau = horizon_s``; saturating, because rows
with ``h`` in the thousands wreck the interior point's scaling: docs/filter.md), so pairs that would touch only beyond
``tau`` seconds do not dominate the filter, while pairs on a collision course within ``tau`` keep the exact cone
row. (The time of closest approach ``-dp.dv / |dv|^2`` would be the wrong clock here: a follower closing slowly
on a queue ahead reaches it long before its closest approach; docs/filter.md records what relaxing it cost.)

Geometry: ``radii (N,)`` are disc radii. Vehicles may be covered by several discs along their heading
(``resp_env.geometry``): pass ``offsets (N, K, 2)`` (world-frame disc centres relative to the agent's centre);
each pair's row is then taken between its two closest discs (the choice is piecewise constant, so gradients
flow through the chosen discs' positions), with the discs moving at the agent's velocity (rotation within a step
neglected).

Absent (padded) agents make their pairs inert: both coefficients 0 and ``h = inert_h > 0`` (never ``inf``, which
turns interior-point solvers to NaN), so they cannot bind and cannot change the solution of present agents
(``inert_absent``).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from resp_env.cbf_params import RETIRED_FIELDS, CBFParams, known_fields  # noqa: F401 (re-exported)
from resp_env.names import CBF_KINDS  # noqa: F401 (the one spelling of the names; re-exported)
from resp_env.cbf_kinds import KINDS, cbf_kind  # noqa: F401 (re-exported)
from resp_env.pair_barriers import normalise_coefficients, pair_incidence, pair_indices  # noqa: F401 (re-exported)
from resp_env.conflict_point import conflict_point_rows


class PairRows(eqx.Module):
    """The C(N,2) pair constraints in structured form (pairs in the paper's order (1,2), (1,3), ..., (N-1,N)).

    Row p couples agents ``i = pair_i[p]`` and ``j = pair_j[p]`` (``pair_indices``) as
    ``coef_i[p] . u_i + coef_j[p] . u_j + h[p] >= -eps``, each agent's own control with its own coefficient.
    Convention for every kind: ``|coef_i|^2 + |coef_j|^2 = 2`` on present pairs (``normalise_coefficients``), so a
    difference row (``coef_j = -coef_i``, ``difference_rows``) has ``|coef_i| = 1``; absent pairs have both
    coefficients 0 and ``h = inert_h`` (``inert_absent``).

    Shapes (P = N (N - 1) / 2): ``coef_i, coef_j (..., P, 2)``, ``h (..., P)``, ``b (..., P)`` (barrier value
    ``|dp|^2 - r^2``, m^2, for every kind), ``distance (..., P)`` (centre distance minus r_ij, m, between the
    closest discs), ``present (..., P)`` (both agents present).

    Pruned rows (``resp_env.pruning``): ``pair_i, pair_j (..., P')`` int32 name the agents of each of ``P'`` row
    slots at run time (``pair_i < pair_j`` on present slots); ``None`` (default) means the static list of all
    C(N,2) pairs above.
    """

    coef_i: Float[Array, "... P 2"]
    coef_j: Float[Array, "... P 2"]
    h: Float[Array, "... P"]
    b: Float[Array, "... P"]
    distance: Float[Array, "... P"]
    present: Bool[Array, "... P"]
    pair_i: Int[Array, "... P"] | None = None
    pair_j: Int[Array, "... P"] | None = None

    def agents(self, n_agents: int) -> tuple[Array, Array]:
        """``(i, j)`` of every row: the run-time slots of pruned rows, else the static ``pair_indices``."""
        if self.pair_i is None:
            return pair_indices(n_agents)
        return self.pair_i, self.pair_j

    @property
    def normal(self) -> Float[Array, "... P 2"]:
        """``coef_i``: the normal ``n`` of a difference row ``n . (u_i - u_j) + h`` (read-only; meaningful only for
        rows with ``coef_j = -coef_i``)."""
        return self.coef_i


def difference_rows(
    normal: Float[Array, "... P 2"],
    h: Float[Array, "... P"],
    b: Float[Array, "... P"],
    distance: Float[Array, "... P"],
    present: Bool[Array, "... P"],
) -> PairRows:
    """Rows ``normal . (u_i - u_j) + h`` in the general form: ``coef_i = normal``, ``coef_j = -normal`` (pass a
    unit ``normal``; absent pairs are not masked here, see ``inert_absent``)."""
    return PairRows(coef_i=normal, coef_j=-normal, h=h, b=b, distance=distance, present=present)


def inert_absent(rows: PairRows, inert_h: float) -> PairRows:
    """``rows`` with every absent pair (``~rows.present``) made inert: both coefficients 0, ``h = inert_h``."""
    keep = rows.present[..., None]
    return dataclasses.replace(
        rows,
        coef_i=jnp.where(keep, rows.coef_i, 0.0),
        coef_j=jnp.where(keep, rows.coef_j, 0.0),
        h=jnp.where(rows.present, rows.h, inert_h),
    )


def _closest_disc_offsets(
    dp: Array, offsets: Float[Array, "... N K 2"], ii: np.ndarray, jj: np.ndarray
) -> Array:
    """``o_i[k*] - o_j[l*]`` of the closest disc pair of every agent pair: ``(..., P, 2)``."""
    rel = offsets[..., ii, :, None, :] - offsets[..., jj, None, :, :]  # (..., P, K, K, 2)
    gap = jnp.sum((dp[..., None, None, :] + rel) ** 2, axis=-1)  # (..., P, K, K)
    k = offsets.shape[-2]
    best = jnp.argmin(jax.lax.stop_gradient(gap).reshape(*gap.shape[:-2], k * k), axis=-1)
    flat = rel.reshape(*rel.shape[:-3], k * k, 2)
    return jnp.take_along_axis(flat, best[..., None, None], axis=-2)[..., 0, :]


def pair_rows(
    states: Float[Array, "... N 4"],
    radii: Float[Array, "... N"],
    present: Bool[Array, "... N"],
    params: CBFParams = CBFParams(),
    offsets: Float[Array, "... N K 2"] | None = None,
    paths: Float[Array, "... N W 2"] | None = None,
    path_mask: Bool[Array, "... N W"] | None = None,
    weights: Float[Array, "... N"] | None = None,
    pairs: tuple[Int[Array, "P"], Int[Array, "P"]] | None = None,
) -> PairRows:
    """Normalised CBF rows of ``params.kind`` for every pair; broadcasts over leading batch axes.

    ``pairs``: optional run-time ``(i, j)`` index arrays ``(P',)`` of the rows wanted (pruned rows, one scene,
    no leading axes); the rows then carry them (``PairRows.pair_i, pair_j``). Default: all C(N,2) pairs.

    ``offsets``: optional disc centres per agent relative to its centre (world frame); the row of a pair is taken
    between its closest discs (``radii`` is then the radius of each disc).

    ``conflict_point`` kind only (``resp_env.conflict_point``; ignored by the others): ``paths (..., N, W, 2)``
    with ``path_mask (..., N, W)`` (default all valid), each agent's path ahead; ``weights = gamma + beta1
    (..., N)`` choose the order at crossings (default: equal weights, so the earlier arrival passes). Without
    ``paths`` the kind is its braking backstop.
    """
    n_agents = states.shape[-2]
    ii, jj = pair_indices(n_agents) if pairs is None else pairs
    dp = states[..., ii, :2] - states[..., jj, :2]
    if offsets is not None:
        dp = dp + _closest_disc_offsets(dp, offsets, ii, jj)
    dv = states[..., ii, 2:] - states[..., jj, 2:]
    r = radii[..., ii] + radii[..., jj] + params.margin
    dist_sq = jnp.sum(dp**2, axis=-1)
    dist = jnp.sqrt(jnp.maximum(dist_sq, params.min_distance**2))
    normal, h = cbf_kind(params.kind).rows(dp, dv, r, dist, params)
    pair_present = present[..., ii] & present[..., jj]
    # sqrt only of positive values: coincident (e.g. padded) agents would otherwise give an infinite derivative
    # and NaN gradients through min_distance.
    distance = jnp.where(dist_sq > 0, jnp.sqrt(jnp.where(dist_sq > 0, dist_sq, 1.0)), 0.0) - r
    rows = difference_rows(normal, h, dist_sq - r**2, distance, pair_present)
    if pairs is not None:
        rows = dataclasses.replace(rows, pair_i=jnp.asarray(ii, jnp.int32), pair_j=jnp.asarray(jj, jnp.int32))
    if cbf_kind(params.kind).uses_paths and paths is not None:
        rows = _with_conflict_rows(rows, states, radii, params, dp, paths, path_mask, weights, pairs)
    return inert_absent(rows, params.inert_h)


def _with_conflict_rows(rows: PairRows, states, radii, params: CBFParams, dp, paths, path_mask, weights,
                        pairs=None) -> PairRows:
    """``rows`` (the braking backstop) replaced by the ``conflict_point`` rows (vmapped over leading axes)."""
    lead = states.shape[:-2]
    if path_mask is None:
        path_mask = jnp.ones(paths.shape[:-1], bool)
    if weights is None:
        weights = jnp.ones(states.shape[:-1], states.dtype)
    args = [jnp.broadcast_to(a, lead + a.shape[a.ndim - tail:])
            for a, tail in ((states, 2), (radii, 1), (paths, 3), (path_mask, 2), (weights, 1), (dp, 2))]
    flat = [a.reshape((-1,) + a.shape[len(lead):]) for a in args]

    def one(s, r, p, m, w, d):
        return conflict_point_rows(s, r, params, p, m, w, d, pairs)

    cp = jax.vmap(one)(*flat) if lead else one(*[a[0] for a in flat])
    unflat = (lambda x: x.reshape(lead + x.shape[1:])) if lead else (lambda x: x)
    return dataclasses.replace(rows, coef_i=unflat(cp.coef_i), coef_j=unflat(cp.coef_j), h=unflat(cp.h))


def pair_condition(
    rows: PairRows, u: Float[Array, "... N 2"]
) -> Float[Array, "... P"]:
    """Row values ``c_i.u_i + c_j.u_j + h`` of controls ``u`` (negative: the condition is violated), evaluated as
    ``c_i.(u_i - u_j) + (c_i + c_j).u_j + h`` so that a difference row rounds exactly as ``n.(u_i - u_j) + h``."""
    if rows.pair_i is None:
        ii, jj = pair_indices(u.shape[-2])
        u_i, u_j = u[..., ii, :], u[..., jj, :]
    else:  # run-time slots (one scene, or leading axes matching u's)
        u_i = jnp.take_along_axis(u, rows.pair_i[..., None], axis=-2)
        u_j = jnp.take_along_axis(u, rows.pair_j[..., None], axis=-2)
    return jnp.sum(rows.coef_i * (u_i - u_j) + (rows.coef_i + rows.coef_j) * u_j, axis=-1) + rows.h


def dense_constraint_matrix(rows: PairRows, n_agents: int | None = None) -> Float[Array, "... P 2N"]:
    """The paper's dense ``G`` (P x 2N): row p holds ``coef_i[p]`` in agent i's columns and ``coef_j[p]``
    in agent j's. ``n_agents`` is needed only for pruned rows (``PairRows.pair_i``)."""
    if rows.pair_i is None:
        n_pairs = rows.h.shape[-1]
        n_agents = int(round((1 + np.sqrt(1 + 8 * n_pairs)) / 2))
        sel = jnp.asarray(pair_incidence(n_agents), dtype=rows.coef_i.dtype)  # (2, P, N)
        sel_i, sel_j = sel[0], sel[1]
    else:
        if n_agents is None:
            raise ValueError("dense_constraint_matrix of pruned rows needs n_agents")
        sel_i = jax.nn.one_hot(rows.pair_i, n_agents, dtype=rows.coef_i.dtype)  # (..., P, N)
        sel_j = jax.nn.one_hot(rows.pair_j, n_agents, dtype=rows.coef_i.dtype)
    g = sel_i[..., :, :, None] * rows.coef_i[..., :, None, :] + sel_j[..., :, :, None] * rows.coef_j[..., :, None, :]
    return g.reshape(*g.shape[:-2], n_agents * 2)


def start_conditions(
    x_a: Float[Array, "... 4"], x_b: Float[Array, "... 4"], r: Float[Array, "..."], params: CBFParams, u_max: float
) -> Bool[Array, "..."]:
    """Whether pairs ``(a, b)`` (broadcast elementwise; ``r`` = radius sum, margin excluded) may start: the
    admission rule of arrivals and of ``reset`` (``resp_env.env``).

    A pair may start when (1) it is apart by more than ``r + margin``; (2) the start condition of ``params.kind``
    holds: the distance HOCBF's ``psi1 = bd + a1 b >= 0``, the cone's ``h = dp.dv + V_q s >= 0``, the braking
    barrier's ``h >= 0``; and (3) it can stop closing within its clearance with one agent braking at ``u_max``:
    ``v_c^2 / (2 u_max) <= D - r - margin``, ``v_c = max(0, -dp.dv / D)``.
    """
    dp = x_a[..., :2] - x_b[..., :2]
    dv = x_a[..., 2:] - x_b[..., 2:]
    r = r + params.margin
    dist_sq = jnp.sum(dp**2, axis=-1)
    dist = jnp.sqrt(jnp.maximum(dist_sq, params.min_distance**2))
    gap = dist - r
    closing = jnp.sum(dp * dv, axis=-1)
    barrier = cbf_kind(params.kind).start_barrier(dp, dv, r, dist, params)
    approach = jnp.maximum(-closing / dist, 0.0)
    can_stop = approach**2 <= 2.0 * u_max * jnp.maximum(gap, 0.0)
    return (gap > 0.0) & (barrier >= 0.0) & can_stop
