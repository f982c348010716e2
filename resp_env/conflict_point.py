"""The ``conflict_point`` CBF kind: rows written where two agents' paths cross, with the order chosen by gamma.

Each agent k carries the path ahead as a polyline ``paths (N, W, 2)`` with a validity mask ``path_mask (N, W)``
(invalid waypoints and zero-length segments are skipped). Its arc position ``s0_k`` is the arc length of its
projection on the nearest segment, ``t_k`` that segment's unit tangent and ``v_k = vel_k . t_k``, ``a_k = u_k .
t_k`` its speed and acceleration along the path. Within a segment ``ds0/dt = v_k`` and ``dv_k/dt = a_k`` exactly
(the segment choice is piecewise constant), which is what every row below differentiates.

Per unordered pair (i, j), vectorised over pairs, one of three relations (docs/filter.md, "Conflict point"):

- **following** (form B): one agent (the passer ``p``) lies within ``path_tolerance`` of the other's path and
  ahead of it. The follower ``y`` follows the passer projected onto its own path (arc ``lam``, tangent ``t*``):
  ``g = lam - s0_y``, ``b = g - d`` with ``d = r_i + r_j + margin + follow_gap``; ``bd = v_p* - v_y`` with
  ``v_p* = vel_p . t*``; row ``a_p* - a_y + follow_a1 bd + follow_a2 b >= 0`` (``a_p* = u_p . t*``). Queues and
  the shared stretch after a merge.
- **crossing** (form A): otherwise, the first crossing of the two polylines (smallest ``s_i + s_j``) whose
  conflict zone neither agent has cleared. ``s_k`` = arc length from the agent to the crossing; the zone extends
  ``c = (r_i + r_j + margin) / max(sin theta, 0.5)`` either side of it (theta the crossing angle). For the order
  "p passes, y yields" the barrier is

      h = (s_y - c) - v_y (tau_p + Delta),    tau_p = max(s_p + c, 0) / max(v_p, v_f),

  (the yielder reaches the zone ``Delta = conflict_headway`` after the passer has left it; ``v_f =
  conflict_speed_floor``). Its row ``hdot + conflict_alpha h >= 0`` is, exactly,

      -(tau_p + Delta) a_y + [v_p > v_f][s_p + c > 0] (v_y (s_p + c) / v_p^2) a_p
          - v_y (1 - [s_p + c > 0] v_p / max(v_p, v_f)) + conflict_alpha h >= 0,

  so below the floor the passer's term vanishes and the drift is exact. The yielder's row is that of the larger
  of this barrier and the stopping barrier ``(s_y - c - conflict_stop_gap) - max(v_y, 0)^2 / (2
  conflict_stop_brake)`` (``yield_row``: it either arrives after the passer has left, or can still stop before
  the zone; a slow passer no longer holds its yielders to a crawl far out). The order is chosen per pair
  (below).
- **none**: no row of its own.

Every pair also has the ``braking`` barrier (``resp_env.cbf``) as its safety backstop: the pair's single row is
the braking row when it has no conflict row, when the conflict row cannot be met inside the box ``|u_c| <=
conflict_brake`` (``h + conflict_brake (|c_i|_1 + |c_j|_1) < 0``), when the braking barrier is below
``backstop_margin`` (m/s: a pair close to needing its braking row is kept apart first), or when it is the
smaller of the two "speed margins" (``h / (tau_p + Delta)`` for A, ``h / max(v_y / b, Delta)`` for the stopping
barrier, ``bd + (follow_a2 / follow_a1) b`` for B, ``h`` for the braking barrier, all m/s): the row of the
minimum of the barriers. Pairs without a path (either mask empty, or the agent farther than
``path_lost_distance`` from it: pushed out of its lane, its projection would hold a
crossing it is nowhere near) get only the braking row.

Order (who yields at a crossing), per pair, vectorised (``choose_passer``): each agent's priority key is its
arrival time at the crossing less ``order_time_per_decade`` (T) seconds per decade of its weight ``w = gamma +
beta1``, ``key = s / max(v, v_f) - T log10 w`` (``order_key``), and the smaller key passes (``stop_gradient``: the
choice is piecewise constant; exact ties: the lower slot). So a weight ratio R overturns an arrival advantage of
``T log10 R`` seconds at any speed (T = 1.25 s: a ratio of 10 outweighs 1.25 s). Feasibility fixes the order
first: an agent that can no longer stop before the zone, ``max(v, 0)^2 > 2 conflict_brake (s - c)``, or that
stands inside any crossing's zone (``|s| < c`` in one of its pairs: it blocks that crossing), cannot yield, so it
passes; if neither can yield, the earlier arrival passes. Then queues (``queue_consistent_order``): where an
agent's leader yields to X, the agent yields to X too.

No cycle of waits: in a cycle of yields ``A -> B -> C -> A`` (each yields to the next) the weight terms cancel,
so a cycle needs ``sum_k (eta_k(yield) - eta_k(pass)) > 0`` over its agents. An agent's arrival times at its
crossings share its speed, so ``eta_k(yield) < eta_k(pass)`` exactly when it meets the crossing it yields at
before the one it passes at; a deadlock (every agent stopped before the crossing where it yields, so never
reaching the one where it passes) makes every term negative: the keys never form one.

Rows are returned normalised, ``|c_i|^2 + |c_j|^2 = 2`` (the braking row's ``c_j = -c_i``, ``|c_i| = 1``).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from resp_env.cbf_params import CBFParams
from resp_env.pair_barriers import (_braking_barrier, _braking_rows, normalise_coefficients, pair_incidence_of,
                                    pair_indices)

MIN_SEGMENT = 1e-6  # m: shorter segments (padding) are skipped
MIN_SIN = 0.5  # floor of sin(theta) in the zone half-length c = r / sin(theta) (merges meet at small angles)
CROSSING_TOLERANCE = 1e-3  # m: segments that meet at a shared vertex count as crossing
FAR = 1e6  # stands for "no crossing"

RELATION_NONE, RELATION_CROSSING, RELATION_FOLLOWING = 0, 1, 2


class Segments(eqx.Module):
    """Segments of each path: start ``a (..., K, 2)``, unit tangent ``unit``, ``length (..., K)``, usable
    ``ok (..., K)`` and arc length at the segment start ``start (..., K)`` (K = W - 1)."""

    a: Float[Array, "... K 2"]
    unit: Float[Array, "... K 2"]
    length: Float[Array, "... K"]
    ok: Bool[Array, "... K"]
    start: Float[Array, "... K"]


def segments(paths: Float[Array, "... W 2"], mask: Bool[Array, "... W"]) -> Segments:
    a, b = paths[..., :-1, :], paths[..., 1:, :]
    d = b - a
    length = jnp.sqrt(jnp.sum(d**2, axis=-1))
    ok = mask[..., :-1] & mask[..., 1:] & (length > MIN_SEGMENT)
    unit = d / jnp.maximum(length, MIN_SEGMENT)[..., None]
    used = jnp.where(ok, length, 0.0)
    start = jnp.cumsum(used, axis=-1) - used
    return Segments(a=a, unit=unit, length=length, ok=ok, start=start)


def _take(x: Array, k: Array) -> Array:
    """``x[..., k, ...]`` along the segment axis (-1 for ``(..., K)``, -2 for ``(..., K, 2)``)."""
    if x.ndim == k.ndim + 1:
        return jnp.take_along_axis(x, k[..., None], axis=-1)[..., 0]
    return jnp.take_along_axis(x, k[..., None, None], axis=-2)[..., 0, :]


def project(points: Float[Array, "... 2"], seg: Segments) -> tuple[Array, Array, Array, Array]:
    """Projection of ``points`` on their paths: ``(arc (...), tangent (..., 2), lateral (...), has_path (...))``.

    The nearest usable segment is chosen (piecewise constant, ``stop_gradient``); on it the arc length
    ``start + (p - a) . unit`` is linear in ``p`` (not clamped to the segment, so it stays differentiable and
    extends the end segments), ``lateral`` is the distance to the (clamped) nearest point."""
    rel = points[..., None, :] - seg.a
    along = jnp.sum(rel * seg.unit, axis=-1)
    foot = seg.a + jnp.clip(along, 0.0, seg.length)[..., None] * seg.unit
    dist_sq = jnp.where(seg.ok, jnp.sum((points[..., None, :] - foot) ** 2, axis=-1), jnp.inf)
    k = jnp.argmin(jax.lax.stop_gradient(dist_sq), axis=-1)
    arc = _take(seg.start, k) + _take(along, k)
    lateral_sq = _take(jnp.where(seg.ok, dist_sq, 0.0), k)
    lateral = jnp.sqrt(jnp.maximum(lateral_sq, 1e-12))
    return arc, _take(seg.unit, k), lateral, jnp.any(seg.ok, axis=-1)


def _cross(a: Array, b: Array) -> Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


class Crossing(eqx.Module):
    """First crossing per pair: arc lengths of the crossing along each path ``arc_i, arc_j (P,)``, ``sin_theta
    (P,)`` of the crossing angle, ``found (P,)``."""

    arc_i: Float[Array, "P"]
    arc_j: Float[Array, "P"]
    sin_theta: Float[Array, "P"]
    found: Bool[Array, "P"]


def first_crossing(seg_i: Segments, seg_j: Segments, s0_i: Array, s0_j: Array, clear: Array) -> Crossing:
    """The crossing of paths i and j (segments ``(P, K, ...)``, arc positions ``s0 (P,)``) with the smallest
    ``s_i + s_j`` among those whose zone (half-length ``clear / max(sin theta, MIN_SIN)``) neither has left.
    Parallel segments never cross (shared stretches are the ``following`` relation)."""
    di = seg_i.unit * seg_i.length[..., None]
    dj = seg_j.unit * seg_j.length[..., None]
    denom = _cross(di[..., :, None, :], dj[..., None, :, :])  # (P, K, K)
    w = seg_j.a[..., None, :, :] - seg_i.a[..., :, None, :]
    scale = seg_i.length[..., :, None] * seg_j.length[..., None, :]
    sin_theta = jnp.abs(denom) / jnp.maximum(scale, MIN_SEGMENT**2)
    usable = seg_i.ok[..., :, None] & seg_j.ok[..., None, :] & (sin_theta > 1e-6)
    safe_denom = jnp.where(usable, denom, 1.0)
    t = _cross(w, dj[..., None, :, :]) / safe_denom
    u = _cross(w, di[..., :, None, :]) / safe_denom
    tol_i = CROSSING_TOLERANCE / jnp.maximum(seg_i.length, MIN_SEGMENT)[..., :, None]
    tol_j = CROSSING_TOLERANCE / jnp.maximum(seg_j.length, MIN_SEGMENT)[..., None, :]
    on = usable & (t >= -tol_i) & (t <= 1 + tol_i) & (u >= -tol_j) & (u <= 1 + tol_j)
    arc_i = seg_i.start[..., :, None] + jnp.clip(t, 0.0, 1.0) * seg_i.length[..., :, None]
    arc_j = seg_j.start[..., None, :] + jnp.clip(u, 0.0, 1.0) * seg_j.length[..., None, :]
    zone = clear[..., None, None] / jnp.maximum(sin_theta, MIN_SIN)
    ahead = on & (arc_i - s0_i[..., None, None] + zone > 0) & (arc_j - s0_j[..., None, None] + zone > 0)
    score = jnp.where(ahead, arc_i - s0_i[..., None, None] + arc_j - s0_j[..., None, None], jnp.inf)
    flat = score.reshape(*score.shape[:-2], -1)
    best = jnp.argmin(jax.lax.stop_gradient(flat), axis=-1)

    def pick(x):
        return jnp.take_along_axis(x.reshape(*x.shape[:-2], -1), best[..., None], axis=-1)[..., 0]

    found = jnp.any(ahead.reshape(flat.shape), axis=-1)
    return Crossing(arc_i=jnp.where(found, pick(arc_i), FAR), arc_j=jnp.where(found, pick(arc_j), FAR),
                    sin_theta=jnp.where(found, pick(sin_theta), 1.0), found=found)


def path_meeting(path_a: Float[Array, "W 2"], path_b: Float[Array, "V 2"], clear: float = 0.0) -> tuple[float, float] | None:
    """Where two paths meet as the conflict-point rows see them (the project's one answer; host values): the arc
    lengths ``(arc_a, arc_b)`` (m, from each path's start) of their ``first_crossing`` with zone half-length
    ``clear / max(sin theta, MIN_SIN)``, or ``None`` when they never cross (shared parallel stretches are the
    ``following`` relation, not a crossing)."""
    seg_a = segments(jnp.asarray(path_a)[None], jnp.ones((1, len(path_a)), bool))
    seg_b = segments(jnp.asarray(path_b)[None], jnp.ones((1, len(path_b)), bool))
    found = first_crossing(seg_a, seg_b, jnp.zeros(1), jnp.zeros(1), jnp.full(1, clear))
    if not bool(found.found[0]):
        return None
    return float(found.arc_i[0]), float(found.arc_j[0])


def crossing_row(s_y, v_y, t_y, s_p, v_p, t_p, zone, params: CBFParams):
    """Form A for the order "p passes, y yields": ``(c_y (P, 2), c_p (P, 2), drift (P,), h (P,), tau_p (P,))``,
    unnormalised: the row is ``c_y . u_y + c_p . u_p + drift >= 0`` (drift includes ``alpha h``)."""
    delta, v_f = params.conflict_headway, params.conflict_speed_floor
    clear_p = s_p + zone
    before = clear_p > 0
    v_bar = jnp.maximum(v_p, v_f)
    tau_p = jnp.maximum(clear_p, 0.0) / v_bar
    h = (s_y - zone) - v_y * (tau_p + delta)
    c_y = -(tau_p + delta)[..., None] * t_y
    gain_p = jnp.where(before & (v_p > v_f), v_y * clear_p / v_bar**2, 0.0)
    c_p = gain_p[..., None] * t_p
    drift = -v_y * (1.0 - jnp.where(before, v_p / v_bar, 0.0)) + params.conflict_alpha * h
    return c_y, c_p, drift, h, tau_p


def stop_row(s_y, v_y, t_y, zone, params: CBFParams):
    """The yielder can still stop before the zone at ``conflict_stop_brake``: ``h = (s_y - c - conflict_stop_gap)
    - max(v_y, 0)^2 / (2 b)``; its row ``hdot + conflict_alpha h >= 0`` is ``-(max(v_y, 0) / b) a_y - v_y +
    conflict_alpha h`` (exact: ``ds/dt = -v``). Returns ``(c_y, drift, h)``."""
    b = params.conflict_stop_brake
    moving = jnp.maximum(v_y, 0.0)
    h = (s_y - zone - params.conflict_stop_gap) - moving**2 / (2.0 * b)
    return -(moving / b)[..., None] * t_y, -v_y + params.conflict_alpha * h, h


def yield_row(s_y, v_y, t_y, s_p, v_p, t_p, zone, params: CBFParams):
    """The yielder's row for the order "p passes, y yields": of the arrival-time barrier (``crossing_row``) and
    the stopping barrier (``stop_row``) the larger one's (the union of their safe sets: the yielder either reaches
    the zone after the passer has left it, or can still stop before it; the max of two barriers stays a barrier
    when the larger one's condition holds). Without the stopping barrier a slow passer (``tau_p`` long) held its
    yielders to a crawl tens of metres out, and a cycle of slow passers crawled for tens of seconds (issue 34).
    Returns ``(c_y, c_p, drift, margin)``, unnormalised; ``margin`` (m/s) compares with the braking backstop."""
    c_y, c_p, drift, h, tau_p = crossing_row(s_y, v_y, t_y, s_p, v_p, t_p, zone, params)
    stop_c_y, stop_drift, stop_h = stop_row(s_y, v_y, t_y, zone, params)
    stopping = stop_h > h
    margin = jnp.where(stopping, stop_h / jnp.maximum(jnp.maximum(v_y, 0.0) / params.conflict_stop_brake,
                                                       params.conflict_headway),
                       h / (tau_p + params.conflict_headway))
    return (jnp.where(stopping[..., None], stop_c_y, c_y), jnp.where(stopping[..., None], 0.0, c_p),
            jnp.where(stopping, stop_drift, drift), margin)


def following_row(g, v_y, t_y, v_p_star, t_star, d, params: CBFParams):
    """Form B: ``(c_y, c_p, drift, b, bd)`` of ``a_p* - a_y + a1 bd + a2 b >= 0`` (``b = g - d``)."""
    b = g - d
    bd = v_p_star - v_y
    drift = params.follow_a1 * bd + params.follow_a2 * b
    return -t_y, t_star, drift, b, bd


def order_key(eta: Array, weight: Array, time_per_decade: float) -> Array:
    """The priority key of an agent at a crossing (the smaller passes): its arrival time ``eta`` (s) less
    ``time_per_decade`` seconds per decade of its weight ``w = gamma + beta1``. A weight ratio ``R`` overturns an
    arrival advantage of ``time_per_decade log10(R)`` seconds, whatever the speeds (docs/filter.md, "Who
    yields")."""
    return eta - time_per_decade * jnp.log10(jnp.maximum(weight, 1e-30))


def choose_passer(key_i, key_j, eta_i, eta_j, i_can_yield, j_can_yield):
    """``True`` where agent i (the pair's lower slot) passes first: feasibility, then the smaller ``order_key``
    (exact ties: agent i); where neither can yield, the earlier arrival ``eta`` (module docstring)."""
    by_key = key_i <= key_j
    by_arrival = eta_i <= eta_j
    both = i_can_yield & j_can_yield
    neither = ~i_can_yield & ~j_can_yield
    return jnp.where(both, by_key, jnp.where(neither, by_arrival, j_can_yield))


QUEUE_DEPTH = 3  # rounds of inheritance: a yield passes down a queue this many followers deep


def queue_consistent_order(i_first, crossing, can_yield_i, can_yield_j, j_leads, i_leads, incidence):
    """``i_first (P,)`` made consistent along queues: a follower cannot cross before its leader, so where an
    agent's leader (an agent ahead on its path, the ``following`` relation) yields to X, the follower yields to X
    too (where it still can stop). Without this, X yields to the follower, stuck behind its leader, while the
    leader waits for X: a cycle of waits through a queue (issue 34). ``incidence (2, P, N)``; a pair where both
    agents inherit a yield keeps its order. ``QUEUE_DEPTH`` rounds (a fixed count, not a loop over agents)."""
    e_i, e_j = incidence[0], incidence[1]
    dtype = e_i.dtype
    # leads[a, b]: a is ahead of b on b's path.
    leads = (jnp.einsum("pa,p,pb->ab", e_j, j_leads.astype(dtype), e_i)
             + jnp.einsum("pa,p,pb->ab", e_i, i_leads.astype(dtype), e_j)) > 0
    order = i_first
    for _ in range(QUEUE_DEPTH):
        # yields[a, b]: a yields to b at their crossing.
        yields = (jnp.einsum("pa,p,pb->ab", e_j, (crossing & order).astype(dtype), e_i)
                  + jnp.einsum("pa,p,pb->ab", e_i, (crossing & ~order).astype(dtype), e_j))
        inherited = jnp.einsum("la,lb->ab", leads.astype(dtype), yields) > 0  # a leader of a yields to b
        inherit_i = crossing & can_yield_i & (jnp.einsum("pa,ab,pb->p", e_i, inherited.astype(dtype), e_j) > 0)
        inherit_j = crossing & can_yield_j & (jnp.einsum("pa,ab,pb->p", e_j, inherited.astype(dtype), e_i) > 0)
        order = jnp.where(inherit_i & ~inherit_j, False, jnp.where(inherit_j & ~inherit_i, True, i_first))
    return order


class ConflictRows(eqx.Module):
    """The pair rows of the ``conflict_point`` kind for one scene (P pairs), normalised ``|c_i|^2 + |c_j|^2 = 2``.

    ``coef_i, coef_j (P, 2)``, ``h (P,)``: row ``coef_i . u_i + coef_j . u_j + h >= -eps``. Diagnostics:
    ``relation (P,)`` (``RELATION_*``: the pair's geometric relation), ``uses_conflict_row (P,)`` (the row is
    form A/B, not the braking backstop), ``i_passes (P,)`` (crossing or following: agent i goes first),
    ``s_i, s_j (P,)`` (arc length to the crossing, m; ``FAR`` without), ``v_i, v_j (P,)`` (speeds along the
    paths, m/s).
    """

    coef_i: Float[Array, "P 2"]
    coef_j: Float[Array, "P 2"]
    h: Float[Array, "P"]
    relation: Int[Array, "P"]
    uses_conflict_row: Bool[Array, "P"]
    i_passes: Bool[Array, "P"]
    s_i: Float[Array, "P"]
    s_j: Float[Array, "P"]
    v_i: Float[Array, "P"]
    v_j: Float[Array, "P"]


def conflict_point_rows(
    states: Float[Array, "N 4"],
    radii: Float[Array, "N"],
    params: CBFParams,
    paths: Float[Array, "N W 2"],
    path_mask: Bool[Array, "N W"],
    weights: Float[Array, "N"],
    disc_dp: Float[Array, "P 2"] | None = None,
    pairs: tuple[Array, Array] | None = None,
) -> ConflictRows:
    """Rows of one scene (module docstring). ``weights = gamma + beta1`` decide the order at crossings
    (``order_key``). ``disc_dp``: the braking backstop's ``p_i - p_j`` between the pair's closest
    discs (``resp_env.cbf.pair_rows`` with ``offsets``; default the centres). Absent pairs are not masked here
    (``pair_rows`` does). ``pairs``: run-time ``(i, j)`` of pruned row slots (default all C(N,2) pairs)."""
    n = states.shape[0]
    ii, jj = pair_indices(n) if pairs is None else pairs
    pos, vel = states[:, :2], states[:, 2:]
    seg = segments(paths, path_mask)
    s0, tangent, lateral, has_path = project(pos, seg)
    # An agent far off its path (pushed out of its lane) is not where its path says: its crossings are unknown.
    has_path = has_path & (lateral <= params.path_lost_distance)
    speed = jnp.sum(vel * tangent, -1)
    seg_i = jax.tree_util.tree_map(lambda x: x[ii], seg)
    seg_j = jax.tree_util.tree_map(lambda x: x[jj], seg)
    r = radii[ii] + radii[jj] + params.margin
    pair_has = has_path[ii] & has_path[jj]

    # Following: the other agent projected onto my path.
    lam_ji, t_ji, lat_ji, _ = project(pos[jj], seg_i)  # j on i's path
    lam_ij, t_ij, lat_ij, _ = project(pos[ii], seg_j)  # i on j's path
    j_leads = pair_has & (lat_ji < params.path_tolerance) & (lam_ji > s0[ii])
    i_leads = pair_has & ~j_leads & (lat_ij < params.path_tolerance) & (lam_ij > s0[jj])
    following = j_leads | i_leads
    d = r + params.follow_gap
    # y = follower, p = leader; per pair choose the orientation.
    g = jnp.where(j_leads, lam_ji - s0[ii], lam_ij - s0[jj])
    t_y = jnp.where(j_leads[:, None], tangent[ii], tangent[jj])
    t_star = jnp.where(j_leads[:, None], t_ji, t_ij)
    vel_y = jnp.where(j_leads[:, None], vel[ii], vel[jj])
    vel_p = jnp.where(j_leads[:, None], vel[jj], vel[ii])
    fb_y, fb_p, fb_drift, fb_b, fb_bd = following_row(
        g, jnp.sum(vel_y * t_y, -1), t_y, jnp.sum(vel_p * t_star, -1), t_star, d, params)
    fb_margin = fb_bd + params.follow_a2 / params.follow_a1 * fb_b

    # Crossing.
    crossing = first_crossing(seg_i, seg_j, s0[ii], s0[jj], r)
    crossing_pair = pair_has & crossing.found & ~following
    zone = r / jnp.maximum(crossing.sin_theta, MIN_SIN)
    s_i = jnp.where(crossing_pair, crossing.arc_i - s0[ii], FAR)
    s_j = jnp.where(crossing_pair, crossing.arc_j - s0[jj], FAR)
    v_i, v_j = speed[ii], speed[jj]
    t_i, t_j = tangent[ii], tangent[jj]
    # Order "i passes" (y = j) and "j passes" (y = i).
    cy_ip, cp_ip, dr_ip, m_ip = yield_row(s_j, v_j, t_j, s_i, v_i, t_i, zone, params)
    cy_jp, cp_jp, dr_jp, m_jp = yield_row(s_i, v_i, t_i, s_j, v_j, t_j, zone, params)
    w_i, w_j = weights[ii], weights[jj]
    brake = params.conflict_brake
    # An agent inside any crossing's zone blocks that crossing: it may not stop to yield anywhere else.
    inside = crossing_pair & (jnp.abs(jnp.stack([s_i, s_j])) < zone)  # (2, P)
    in_zone = jnp.einsum("kp,kpn->n", inside.astype(states.dtype), pair_incidence_of(ii, jj, n, states.dtype)) > 0
    can_yield_i = (jnp.maximum(v_i, 0.0) ** 2 <= 2.0 * brake * (s_i - zone)) & ~in_zone[ii]
    can_yield_j = (jnp.maximum(v_j, 0.0) ** 2 <= 2.0 * brake * (s_j - zone)) & ~in_zone[jj]
    v_f = params.conflict_speed_floor
    eta_i, eta_j = s_i / jnp.maximum(v_i, v_f), s_j / jnp.maximum(v_j, v_f)
    key_i = order_key(eta_i, w_i, params.order_time_per_decade)
    key_j = order_key(eta_j, w_j, params.order_time_per_decade)
    i_first = choose_passer(key_i, key_j, eta_i, eta_j, can_yield_i, can_yield_j)
    incidence = pair_incidence_of(ii, jj, n, states.dtype)
    i_first = jax.lax.stop_gradient(queue_consistent_order(
        i_first, crossing_pair, can_yield_i, can_yield_j, j_leads, i_leads, incidence))
    ip = i_first[:, None]
    cr_i = jnp.where(ip, cp_ip, cy_jp)  # coefficient of u_i
    cr_j = jnp.where(ip, cy_ip, cp_jp)
    cr_drift = jnp.where(i_first, dr_ip, dr_jp)
    cr_margin = jnp.where(i_first, m_ip, m_jp)

    # Form B in (i, j) orientation.
    fb_i = jnp.where(j_leads[:, None], fb_y, fb_p)
    fb_j = jnp.where(j_leads[:, None], fb_p, fb_y)

    c_i = jnp.where(following[:, None], fb_i, cr_i)
    c_j = jnp.where(following[:, None], fb_j, cr_j)
    drift = jnp.where(following, fb_drift, cr_drift)
    margin = jnp.where(following, fb_margin, cr_margin)
    has_row = following | crossing_pair

    # Backstop: the braking barrier (resp_env.cbf).
    dp = pos[ii] - pos[jj] if disc_dp is None else disc_dp
    dv = vel[ii] - vel[jj]
    dist = jnp.sqrt(jnp.maximum(jnp.sum(dp**2, -1), params.min_distance**2))
    bk_n, bk_h = _braking_rows(dp, dv, r, dist, params)
    bk_margin = _braking_barrier(jnp.sum(dp * dv, -1) / dist, dist - r, params)
    reachable = drift + brake * (jnp.sum(jnp.abs(c_i), -1) + jnp.sum(jnp.abs(c_j), -1)) >= 0
    use = has_row & reachable & (margin <= bk_margin) & (bk_margin > params.backstop_margin)
    c_i, c_j, h = normalise_coefficients(c_i, c_j, drift, 1e-6)
    relation = jnp.where(following, RELATION_FOLLOWING, jnp.where(crossing_pair, RELATION_CROSSING, RELATION_NONE))
    return ConflictRows(
        coef_i=jnp.where(use[:, None], c_i, bk_n),
        coef_j=jnp.where(use[:, None], c_j, -bk_n),
        h=jnp.where(use, h, bk_h),
        relation=relation.astype(jnp.int32),
        uses_conflict_row=use,
        i_passes=jnp.where(following, i_leads, i_first),
        s_i=s_i, s_j=s_j, v_i=v_i, v_j=v_j,
    )
