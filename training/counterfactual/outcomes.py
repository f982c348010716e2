"""Outcomes of one replay (``resp_env.rollout.Trajectory`` of one world, fixed roster), per agent slot.

- ``min_distance`` (m): smallest clearance ``|p_i - p_j| - r_i - r_j`` to any other agent over the replay;
  ``collision``: it went below 0.
- ``distance_travelled`` (m), ``control_effort`` (``sum |u|^2 dt``), ``deviation`` (``sum |u - u_des|^2 dt``),
  ``gamma_mean`` (the gamma the filter used, averaged over the replay).
- Route and physics (what a person checks first): ``max_speed`` (m/s, norm) and ``max_speed_component`` (m/s,
  the largest ``|v_x|``, ``|v_y|``: the env's speed limit is per component); ``max_reverse_speed`` (m/s, the
  largest speed *backwards* along the agent's route, ``-v . t`` with ``t`` the route's unit tangent at the
  agent's nearest route point) and ``max_off_route`` (m, the largest distance to the route polyline).
  ``against_route``: ``max_reverse_speed > REVERSE_TOLERANCE`` (driving backwards along it); ``off_route``:
  ``max_off_route > OFF_ROUTE_TOLERANCE`` (the linear-feedback desired policy lags on curves, so a fast turning
  agent drifts a few metres outwards in factual replays too: compare with the factual replay).
- ``arrival_s``: the time (s from the replay's start) at which the agent reaches its *reference* point: the first
  time its progress along its route (the arc length of its nearest route point) reaches the reference's, linearly
  interpolated between steps; None if it has not reached it when the replay ends. ``delay_s`` of a counterfactual
  is ``arrival_s(counterfactual) - arrival_s(factual)`` at the same reference (positive: later). When only the
  factual agent arrives, the delay is censored: at least ``T_end - arrival_s(factual)``
  (``delay_censored``). The reference is named by whoever calls (``resp counterfactual``: the end of the
  recorded path; ``resp eval counterfactual``: the conflict point).
"""

from __future__ import annotations

import functools

import numpy as np
from resp_env.filter import FilterInputs, binding_pairs
from resp_env.cbf import pair_indices

REVERSE_TOLERANCE = 0.5  # m/s backwards along the route
OFF_ROUTE_TOLERANCE = 2.5  # m from the route polyline (about half a lane plus the waypoint lookahead's corner cut)


def project_on_route(points: np.ndarray, route: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest route points of ``points (..., 2)`` on the polyline ``route (W, 2)``: arc length ``(...)`` (m from
    the route's first point), distance to the route ``(...)`` and the unit tangent there ``(..., 2)``."""
    pts = np.asarray(points, np.float64)
    shape = pts.shape[:-1]
    flat = pts.reshape(-1, 2)
    route = np.asarray(route, np.float64)
    seg = route[1:] - route[:-1]
    seg_len = np.linalg.norm(seg, axis=-1)
    keep = seg_len > 1e-9
    if not keep.any():  # a route of one point
        dist = np.linalg.norm(flat - route[0], axis=-1)
        return np.zeros(shape), dist.reshape(shape), np.zeros(shape + (2,))
    a, seg, seg_len = route[:-1][keep], seg[keep], seg_len[keep]
    tangent = seg / seg_len[:, None]
    start = np.concatenate([[0.0], np.cumsum(seg_len)])[:-1]
    rel = flat[:, None, :] - a[None]  # (P, S, 2)
    along = np.clip(np.sum(rel * tangent, axis=-1), 0.0, seg_len)
    dist = np.linalg.norm(rel - along[..., None] * tangent, axis=-1)
    k = np.argmin(dist, axis=1)
    rows = np.arange(len(flat))
    return ((start[k] + along[rows, k]).reshape(shape), dist[rows, k].reshape(shape),
            tangent[k].reshape(shape + (2,)))


def arrival_time(progress: np.ndarray, target: float, dt: float) -> float | None:
    """First time ``progress (K,)`` (arc length at times ``0, dt, ..``) reaches ``target``, interpolated; None
    if it never does."""
    reached = np.flatnonzero(progress >= target)
    if not reached.size:
        return None
    k = int(reached[0])
    if k == 0:
        return 0.0
    step = progress[k] - progress[k - 1]
    frac = (target - progress[k - 1]) / step if step > 0 else 1.0
    return float((k - 1 + frac) * dt)


def positions(traj) -> np.ndarray:
    """Positions ``(T+1, N, 2)``: the start and after every step."""
    return np.concatenate([np.asarray(traj.states)[:1, :, :2], np.asarray(traj.final_states)[..., :2]])


def velocities(traj) -> np.ndarray:
    return np.concatenate([np.asarray(traj.states)[:1, :, 2:], np.asarray(traj.final_states)[..., 2:]])


def agent_outcomes(traj, dt: float, references: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-slot outcomes ``(N,)`` of one replay (module docstring); ``references (N, 2)``: each agent's reference
    point (NaN rows: none), for ``arrival_s`` (NaN where not reached or no reference)."""
    acted = np.asarray(traj.acted)
    pos = np.asarray(traj.final_states)[..., :2]  # (T, N, 2) after each step
    radii = np.asarray(traj.radii)[0]
    n = acted.shape[1]
    gap = np.linalg.norm(pos[:, :, None] - pos[:, None, :], axis=-1) - radii[None, :, None] - radii[None, None, :]
    both = acted[:, :, None] & acted[:, None, :] & ~np.eye(n, dtype=bool)[None]
    gap = np.where(both, gap, np.inf)
    path = positions(traj)
    travelled = (np.linalg.norm(np.diff(path, axis=0), axis=-1) * acted).sum(0)
    u, u_des = np.asarray(traj.u_safe), np.asarray(traj.u_des)
    gamma = np.where(acted, np.asarray(traj.gamma), np.nan)
    vel = velocities(traj)
    route = np.asarray(traj.route)[0]  # (N, W, 2): fixed during a replay
    alive = np.concatenate([acted[:1], acted], axis=0)  # (T+1, N)
    reverse, off_route, arrival = np.zeros(n), np.zeros(n), np.full(n, np.nan)
    for i in range(n):
        if not acted[:, i].any():
            continue
        arc, dist, tangent = project_on_route(path[:, i], route[i])
        backwards = -np.sum(vel[:, i] * tangent, axis=-1)
        reverse[i] = float(np.max(np.where(alive[:, i], backwards, -np.inf)))
        off_route[i] = float(np.max(np.where(alive[:, i], dist, 0.0)))
        if references is not None and np.isfinite(references[i]).all():
            target, _, _ = project_on_route(np.asarray(references[i], np.float64), route[i])
            t = arrival_time(arc, float(target), dt)
            arrival[i] = np.nan if t is None else t
    speed = np.where(alive, np.linalg.norm(vel, axis=-1), 0.0)
    return {
        "min_distance": gap.min(axis=(0, 2)), "collision": (gap < 0).any(axis=(0, 2)), "distance_travelled": travelled,
        "control_effort": ((u**2).sum(-1) * acted).sum(0) * dt,
        "deviation": (((u - u_des) ** 2).sum(-1) * acted).sum(0) * dt,
        "gamma_mean": np.nanmean(np.where(acted.any(0), gamma, 0.0), axis=0),
        "max_speed": speed.max(0), "max_speed_component": np.where(alive[..., None], np.abs(vel), 0.0).max((0, 2)),
        "max_reverse_speed": np.maximum(reverse, 0.0), "max_off_route": off_route,
        "against_route": reverse > REVERSE_TOLERANCE, "off_route": off_route > OFF_ROUTE_TOLERANCE,
        "arrival_s": arrival,
    }


def delay(arrival_factual: float, arrival_counterfactual: float, end_s: float) -> tuple[float | None, bool]:
    """``(delay_s, censored)`` at one reference (module docstring); ``(None, False)`` when the factual agent
    never arrives."""
    if not np.isfinite(arrival_factual):
        return None, False
    if not np.isfinite(arrival_counterfactual):
        return float(end_s - arrival_factual), True
    return float(arrival_counterfactual - arrival_factual), False


def pair_gap(traj, a: int, b: int) -> float:
    """Smallest clearance (m) between slots ``a`` and ``b`` over the replay."""
    pos = np.asarray(traj.final_states)[..., :2]
    radii = np.asarray(traj.radii)[0]
    return float((np.linalg.norm(pos[:, a] - pos[:, b], axis=-1) - radii[a] - radii[b]).min())


@functools.lru_cache(maxsize=None)
def _binding_program():
    import jax

    @functools.partial(jax.jit, static_argnames="params")
    def over_time(u_des, states, gamma, present, radii, route, params):
        return jax.vmap(lambda u, x, g, m, r, p: binding_pairs(FilterInputs(u, x, g, m, r, paths=p), params))(
            u_des, states, gamma, present, radii, route)

    return over_time


def _binding_over_time(u_des, states, gamma, present, radii, route, params):
    """``binding_pairs`` at every step ``(T, P)`` of one replay (one compiled program per shape and params)."""
    return _binding_program()(u_des, states, gamma, present, radii, route, params=params)


def pair_row_binds(traj, a: int, b: int, filter_params) -> bool:
    """Does the CBF row of pair ``(a, b)`` bind at some step of the replay: would the two agents' unconstrained
    optima (``resp_env.filter.unconstrained_optimum``, clipped into the box) violate it? (If it never binds, no gamma of theirs can
    change what they do to each other.) The rows are the filter's own (``resp_env.filter.binding_pairs``): the
    replay's routes are the paths ahead, so the ``conflict_point`` kind is measured on its crossing rows, not on
    its braking backstop."""
    import jax.numpy as jnp

    states, present = jnp.asarray(np.asarray(traj.states)[:-1]), jnp.asarray(np.asarray(traj.acted))
    gamma = jnp.asarray(np.asarray(traj.gamma), states.dtype)
    u_des = jnp.asarray(np.asarray(traj.u_des), states.dtype)
    radii = jnp.asarray(np.asarray(traj.radii)[:-1], states.dtype)
    route = jnp.asarray(np.asarray(traj.route)[:-1], states.dtype)
    binds = np.asarray(_binding_over_time(u_des, states, gamma, present, radii, route, filter_params))
    ii, jj = pair_indices(states.shape[1])
    lo, hi = min(a, b), max(a, b)
    p = int(np.flatnonzero((ii == lo) & (jj == hi))[0])
    return bool(binds[:, p].any())


__all__ = ["OFF_ROUTE_TOLERANCE", "REVERSE_TOLERANCE", "agent_outcomes", "arrival_time", "delay", "pair_gap",
           "pair_row_binds", "positions", "project_on_route"]
