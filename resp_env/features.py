"""Ego-centred scene features: what a learned policy sees, built the same way offline and online.

The recorded-data pipeline (``training.data.scenes``) and learned policies running in the simulator both turn a
window of world-frame agent states into a ``resp_env.sample.SceneSample`` with these functions, so a policy sees
online exactly the features it was trained on.

Ego frame (as in ``resp_env.sample``): origin at the ego's position at the conditioning time T (the last history
step), x-axis along the ego's heading ``psi`` at T. A world point ``p`` maps to ``R(-yaw) (p - origin)``, a
world vector ``v`` (velocity, acceleration) to ``R(-yaw) v``, a world angle ``a`` to ``wrap(a - yaw)``.
Masked entries (agent not observed at that step) are zero in every output.

Every function is pure and works on NumPy arrays (computed in NumPy, float64 stays float64: the data pipeline
uses that) and on JAX arrays (jit- and vmap-able: learned policies use that). Shapes broadcast over leading batch
axes ``*B``; ``T`` is the history length, ``N`` the number of agent slots (slot 0 is the ego).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from resp_env.desired import DesiredContext, DesiredPolicy
from resp_env.dynamics import DEFAULT_DT
from resp_env.sample import SceneSample

# Below this speed (m/s) the velocity direction is noise; headings derived from velocity hold the last value.
HEADING_MIN_SPEED = 0.2


def _xp(*arrays: Any):
    """The array namespace of the inputs: JAX if any is a JAX array (or tracer), else NumPy."""
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def wrap_angle(angle):
    """Wrap to ``[-pi, pi)``; any shape."""
    xp = _xp(angle)
    return (angle + xp.pi) % (2 * xp.pi) - xp.pi


def rotate(vectors, angle):
    """Rotate ``vectors (..., 2)`` counter-clockwise by ``angle (...)`` (broadcast against ``vectors[..., 0]``)."""
    xp = _xp(vectors, angle)
    c, s = xp.cos(angle), xp.sin(angle)
    x, y = vectors[..., 0], vectors[..., 1]
    return xp.stack([c * x - s * y, s * x + c * y], axis=-1)


def world_to_ego(points, origin, yaw):
    """World points ``(..., 2)`` into the ego frame; ``origin (..., 2)`` and ``yaw (...)`` broadcast against them."""
    return rotate(points - origin, -yaw)


def ego_to_world(points, origin, yaw):
    """Inverse of ``world_to_ego``: ``R(yaw) p + origin``."""
    return rotate(points, yaw) + origin


def step_heading(velocity: Float[Array, "N 2"], held: Float[Array, "N"],
                 min_speed: float = HEADING_MIN_SPEED) -> Float[Array, "N"]:
    """The heading (rad) of one new step: along ``velocity``, or ``held`` where the agent is slower than
    ``min_speed`` (the rule of ``heading_from_velocity``, one step at a time: simulated double integrators have no
    yaw). Differentiable everywhere: slow agents take a dummy velocity, since the gradients of ``arctan2`` at 0 are
    NaN and ``where`` would multiply them by 0 rather than drop them."""
    moving = jnp.sum(velocity**2, axis=-1) >= min_speed**2
    vx = jnp.where(moving, velocity[..., 0], 1.0)
    vy = jnp.where(moving, velocity[..., 1], 0.0)
    return jnp.where(moving, jnp.arctan2(vy, vx), held)


def heading_from_velocity(velocity, mask, min_speed: float = HEADING_MIN_SPEED):
    """Heading (rad) ``atan2(vy, vx)`` over a history, ``velocity (*B, T, N, 2)``, ``mask (*B, T, N)`` -> ``(*B, T, N)``.

    Where the agent is slower than ``min_speed`` (or unobserved) the heading holds its last defined value; before
    the first defined value it takes the first defined one (0 if it never moves). This is how psi is obtained for
    agents without a recorded yaw (pedestrian files, simulator double integrators).
    """
    xp = _xp(velocity, mask)
    raw = xp.arctan2(velocity[..., 1], velocity[..., 0])
    defined = mask & (xp.hypot(velocity[..., 0], velocity[..., 1]) >= min_speed)
    n_steps = raw.shape[-2]
    # Backward pass finds the first defined heading, forward pass holds the last one (T is small and static).
    first = xp.zeros_like(raw[..., 0, :])
    for t in reversed(range(n_steps)):
        first = xp.where(defined[..., t, :], raw[..., t, :], first)
    held = first
    out = []
    for t in range(n_steps):
        held = xp.where(defined[..., t, :], raw[..., t, :], held)
        out.append(held)
    return xp.stack(out, axis=-2)


def recent_acceleration(velocity, mask, window: int, dt: float = DEFAULT_DT):
    """Causal recent acceleration at the last step: ``(v_T - v_{T-k}) / (k dt)`` with the largest ``k <= window``
    for which both steps are observed (0 if none). ``velocity (*B, T, N, 2)``, ``mask (*B, T, N)`` -> ``(*B, N, 2)``.
    """
    xp = _xp(velocity, mask)
    last = velocity[..., -1, :, :]
    accel = xp.zeros_like(last)
    for k in range(1, min(window, velocity.shape[-3] - 1) + 1):
        valid = mask[..., -1, :] & mask[..., -1 - k, :]
        diff = (last - velocity[..., -1 - k, :, :]) / (k * dt)
        accel = xp.where(valid[..., None], diff, accel)
    return accel


def recent_yaw_rate(heading, mask, window: int, dt: float = DEFAULT_DT):
    """Causal recent yaw rate (rad/s) at the last step, the angle analogue of ``recent_acceleration``:
    ``wrap(psi_T - psi_{T-k}) / (k dt)``. ``heading (*B, T, N)``, ``mask (*B, T, N)`` -> ``(*B, N)``.
    """
    xp = _xp(heading, mask)
    last = heading[..., -1, :]
    rate = xp.zeros_like(last)
    for k in range(1, min(window, heading.shape[-2] - 1) + 1):
        valid = mask[..., -1, :] & mask[..., -1 - k, :]
        diff = wrap_angle(last - heading[..., -1 - k, :]) / (k * dt)
        rate = xp.where(valid, diff, rate)
    return rate


def nearest_slots(positions, present, ego, n_slots: int):
    """Indices of each ego and its ``n_slots - 1`` nearest present agents (L2), ego first, then by distance.

    ``positions (M, 2)``, ``present (M,)``, ``ego`` an index into M (or ``(E,)`` indices) -> ``(n_slots,)``
    (or ``(E, n_slots)``) int, ``-1`` for empty slots. Ties keep the input order.
    """
    xp = _xp(positions, present)
    ego = xp.asarray(ego)
    offset = positions - positions[ego][..., None, :]
    dist = xp.hypot(offset[..., 0], offset[..., 1])
    dist = xp.where(present, dist, xp.inf)
    dist = xp.where(xp.arange(positions.shape[0]) == ego[..., None], -1.0, dist)
    if positions.shape[0] < n_slots:
        pad = xp.full(dist.shape[:-1] + (n_slots - positions.shape[0],), xp.inf, dist.dtype)
        dist = xp.concatenate([dist, pad], axis=-1)
    order = np.argsort(dist, axis=-1, kind="stable") if xp is np else jnp.argsort(dist, axis=-1, stable=True)
    order = order[..., :n_slots]
    return xp.where(xp.isfinite(xp.take_along_axis(dist, order, axis=-1)), order, -1)


def agent_history_features(states, heading, mask, agent_type, ego_origin, ego_yaw):
    """Per-agent history ``[type, x, y, vx, vy, psi]`` in the ego frame.

    ``states (*B, T, N, 4)`` world ``[px, py, vx, vy]``; ``heading (*B, T, N)`` world psi; ``mask (*B, T, N)``;
    ``agent_type (*B, N)`` (0 vehicle, 1 pedestrian/bicycle); ``ego_origin (*B, 2)``; ``ego_yaw (*B,)``
    -> ``(*B, T, N, 6)``, zero where masked.
    """
    xp = _xp(states, heading, mask, agent_type, ego_origin, ego_yaw)
    origin = ego_origin[..., None, None, :]
    yaw = ego_yaw[..., None, None]
    pos = world_to_ego(states[..., :2], origin, yaw)
    vel = rotate(states[..., 2:], -yaw)
    psi = wrap_angle(heading - yaw)
    kind = xp.broadcast_to(agent_type[..., None, :], mask.shape).astype(pos.dtype)
    feats = xp.concatenate([kind[..., None], pos, vel, psi[..., None]], axis=-1)
    return xp.where(mask[..., None], feats, 0.0)


def scene_max_speed(velocity, mask):
    """The scene's maximum observed speed over its history and agents: ``(*B, T, N, 2)`` -> ``(*B,)``."""
    xp = _xp(velocity, mask)
    speed = xp.where(mask, xp.hypot(velocity[..., 0], velocity[..., 1]), 0.0)
    return speed.max(axis=(-2, -1))


def observe_scene(
    states,
    heading,
    mask,
    agent_type,
    radii,
    *,
    desired: DesiredPolicy,
    desired_speed=None,
    recent_window: int = 3,
    dt: float = DEFAULT_DT,
    control=None,
    future=None,
    future_mask=None,
    horizon: int = 0,
) -> SceneSample:
    """Build the ``SceneSample`` of a window of world-frame observations (slot 0 is the ego).

    Inputs (world frame): ``states (*B, T, N, 4)``, ``heading (*B, T, N)`` (recorded yaw, or
    ``heading_from_velocity``), ``mask (*B, T, N)``, ``agent_type (*B, N)``, ``radii (*B, N)``. The ego (slot 0)
    must be observed at the last step. ``desired_speed``: ``None`` for the scene maximum
    (``scene_max_speed``), else a scalar, ``(*B,)`` or one per agent ``(*B, N)``. Optional ground truth: ``control (*B, N, 2)`` (observed
    acceleration at T, world frame; zeros if ``None``), ``future (*B, H, N, 2)`` world positions with
    ``future_mask (*B, H, N)`` (``H = horizon`` empty steps if ``None``).

    The desired context is causal (it uses only the history): heading = psi at T, recent acceleration and yaw
    rate over the last ``recent_window`` steps; ``u_des = desired(states_T, context, history, history_mask)`` (a
    ``resp_env.desired.DesiredPolicy``; a learned one reads the ego-frame history).
    """
    xp = _xp(states, heading, mask, agent_type, radii)
    ego_origin = states[..., -1, 0, :2]
    ego_yaw = heading[..., -1, 0]
    history = agent_history_features(states, heading, mask, agent_type, ego_origin, ego_yaw)
    present = mask[..., -1, :]
    local_states = history[..., -1, :, 1:5]
    local_velocity = history[..., 3:5]
    if desired_speed is None:
        speed = scene_max_speed(states[..., 2:], mask)
    else:
        speed = xp.asarray(desired_speed, states.dtype)
    speed = xp.asarray(speed)
    if speed.ndim < present.ndim:  # one speed per scene (a scalar or (*B,)); (*B, N) is one per agent
        speed = speed[..., None]
    speed = xp.broadcast_to(speed, present.shape).astype(states.dtype)
    context = DesiredContext(
        desired_speed=xp.where(present, speed, 0.0),
        heading=history[..., -1, :, 5],
        recent_accel=xp.where(present[..., None], recent_acceleration(local_velocity, mask, recent_window, dt), 0.0),
        yaw_rate=xp.where(present, recent_yaw_rate(history[..., 5], mask, recent_window, dt), 0.0),
    )
    u_des = xp.asarray(desired(local_states, context, history, mask)).astype(states.dtype)
    u_des = xp.where(present[..., None], u_des, 0.0)
    if control is None:
        u = xp.zeros_like(local_states[..., :2])
    else:
        u = xp.where(present[..., None], rotate(control, -ego_yaw[..., None]), 0.0)
    if future is None:
        shape = present.shape[:-1] + (horizon,) + present.shape[-1:]
        future_local = xp.zeros(shape + (2,), states.dtype)
        future_mask = xp.zeros(shape, bool)
    else:
        future_local = world_to_ego(future, ego_origin[..., None, None, :], ego_yaw[..., None, None])
        future_local = xp.where(future_mask[..., None], future_local, 0.0)
    zeros = xp.zeros(present.shape, states.dtype)
    return SceneSample(
        history=history,
        history_mask=mask,
        states=xp.where(present[..., None], local_states, 0.0),
        present=present,
        radii=xp.where(present, radii, 0.0).astype(states.dtype),
        u=u,
        u_des=u_des,
        desired=context,
        future=future_local,
        future_mask=future_mask,
        gamma_true=zeros,
        gamma_known=xp.zeros(present.shape, bool),
        ego_origin=ego_origin,
        ego_yaw=ego_yaw,
    )
