"""Route following on waypoint polylines: which waypoint an agent heads to, and when it has left at the exit.

A route is ``(W, 2)`` waypoints; waypoint 0 is the entry and ``W - 1`` the exit. ``lane_heading`` is the pure
pursuit of the ``lane_following`` desired policy: towards the point ``max(LANE_MIN_LOOKAHEAD, LANE_LOOKAHEAD_S *
speed)`` ahead along the path, so an agent off its path steers back onto it. Shorter routes are padded by
repeating their last waypoint (zero-length segments are passed at once). An agent heading to waypoint ``k`` has
*passed* it once its position, projected on the segment ``k-1 -> k``, lies within ``lookahead`` of it (the exit
uses no lookahead: it must really be crossed). All functions broadcast over a leading slot axis ``(N, ...)``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from resp_env.conflict_point import Segments, project, segments

LANE_LOOKAHEAD_S = 1.0  # s: the pursued point lies this far ahead at the agent's speed ...
LANE_MIN_LOOKAHEAD = 3.0  # m: ... and at least this far


def _passed(position: Array, route: Array, index: Array, lookahead: float) -> Array:
    """Whether each agent has passed waypoint ``index`` (shapes ``(N, 2)``, ``(N, W, 2)``, ``(N,)``)."""
    n_waypoints = route.shape[-2]
    target = jnp.take_along_axis(route, index[:, None, None], axis=1)[:, 0]
    previous = jnp.take_along_axis(route, jnp.maximum(index - 1, 0)[:, None, None], axis=1)[:, 0]
    segment = target - previous
    length = jnp.linalg.norm(segment, axis=-1)
    along = jnp.sum((position - target) * segment, axis=-1) / jnp.maximum(length, 1e-6)
    margin = jnp.where(index >= n_waypoints - 1, 0.0, lookahead)
    return (length < 1e-6) | (along >= -margin)


def advance_waypoints(
    position: Float[Array, "N 2"], route: Float[Array, "N W 2"], index: Int[Array, "N"], lookahead: float
) -> tuple[Int[Array, "N"], Bool[Array, "N"]]:
    """Move each agent's target past every waypoint it has passed; returns ``(new_index, passed_exit)``.

    Unrolled ``W`` times (W is small and static), so a step may skip several close or padded waypoints.
    """
    n_waypoints = route.shape[-2]
    last = n_waypoints - 1
    for _ in range(n_waypoints):
        passed = _passed(position, route, index, lookahead)
        index = jnp.where(passed & (index < last), index + 1, index)
    exited = (index >= last) & _passed(position, route, index, lookahead)
    return index, exited


def target_heading(position: Float[Array, "N 2"], route: Float[Array, "N W 2"], index: Int[Array, "N"]) -> Float[Array, "N"]:
    """Heading (rad) from each agent to its target waypoint; along the last segment once on top of it."""
    target = jnp.take_along_axis(route, index[:, None, None], axis=1)[:, 0]
    previous = jnp.take_along_axis(route, jnp.maximum(index - 1, 0)[:, None, None], axis=1)[:, 0]
    to_target = target - position
    near = jnp.linalg.norm(to_target, axis=-1, keepdims=True) < 1e-3
    direction = jnp.where(near, target - previous, to_target)
    return jnp.arctan2(direction[:, 1], direction[:, 0])


PURSUIT_MIN_DISTANCE = 2.0  # m: a waypoint closer than this is pursued as if this far (bounded yaw rates)


def pursuit_yaw_rate(states: Float[Array, "N 4"], route: Float[Array, "N W 2"], index: Int[Array, "N"],
                     max_rate: float) -> Float[Array, "N"]:
    """The yaw rate (rad/s) that turns each agent's velocity onto the circular arc through its target waypoint
    (pure pursuit): ``v kappa = 2 v sin(alpha) / L = 2 (v x d) / |d|^2``, with ``d`` the vector to the waypoint
    (``|d|`` floored at ``PURSUIT_MIN_DISTANCE``) and ``alpha`` its angle from the velocity; clipped to
    ``+-max_rate``. It is the env's stand-in for an agent's own recent yaw rate, which recorded data give a desired
    policy that reads ``DesiredContext.yaw_rate`` (``free_flow``'s turn term): without it such an agent turns
    only through its gain towards the waypoint's heading and runs wide of every turn. Smooth in the state (no
    division by the speed: a standing agent gets 0)."""
    to_target = target_point(route, index) - states[:, :2]
    distance_sq = jnp.maximum(jnp.sum(to_target**2, -1), PURSUIT_MIN_DISTANCE**2)
    cross = states[:, 2] * to_target[:, 1] - states[:, 3] * to_target[:, 0]
    return jnp.clip(2.0 * cross / distance_sq, -max_rate, max_rate)


def target_point(route: Float[Array, "N W 2"], index: Int[Array, "N"]) -> Float[Array, "N 2"]:
    """The waypoint each agent is heading to."""
    return jnp.take_along_axis(route, index[:, None, None], axis=1)[:, 0]


def point_at_arc(seg: Segments, arc: Float[Array, "..."]) -> Float[Array, "... 2"]:
    """The point at arc length ``arc`` along each path (``segments``), on the last usable segment that starts
    before it (extended along its tangent beyond the path's end)."""
    started = seg.ok & (seg.start <= arc[..., None])
    n = seg.ok.shape[-1]
    last = n - 1 - jnp.argmax(started[..., ::-1], axis=-1)
    k = jnp.where(jnp.any(started, axis=-1), last, jnp.argmax(seg.ok, axis=-1))
    take = lambda x: jnp.take_along_axis(x, k[..., None], axis=-1)[..., 0]  # noqa: E731
    a = jnp.stack([take(seg.a[..., 0]), take(seg.a[..., 1])], -1)
    unit = jnp.stack([take(seg.unit[..., 0]), take(seg.unit[..., 1])], -1)
    return a + (arc - take(seg.start))[..., None] * unit


def lane_heading(position: Float[Array, "... 2"], speed: Float[Array, "..."], paths: Float[Array, "... W 2"],
                 path_mask: Bool[Array, "... W"], fallback: Float[Array, "..."]) -> Float[Array, "..."]:
    """Heading (rad) from each agent to the point ``max(LANE_MIN_LOOKAHEAD, LANE_LOOKAHEAD_S * speed)`` ahead of
    its projection along its path (pure pursuit); ``fallback`` for agents without a usable path."""
    seg = segments(paths, path_mask)
    arc, _, _, has_path = project(position, seg)
    ahead = arc + jnp.maximum(LANE_MIN_LOOKAHEAD, LANE_LOOKAHEAD_S * speed)
    d = point_at_arc(seg, ahead) - position
    return jnp.where(has_path, jnp.arctan2(d[..., 1], d[..., 0]), fallback)
