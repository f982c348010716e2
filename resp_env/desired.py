"""Desired-control policies u_des, shared by the simulator and the data pipeline.

The desired policy defines what "deviation" means for the responsibility filter, so it is a named, recorded
choice of every dataset and run. All policies are pure functions of the agents' states and a ``DesiredContext``;
they broadcast over leading axes.

Shapes: ``states (..., N, 4)`` with rows ``[px, py, vx, vy]``; every context field is ``(..., N)`` or
``(..., N, 2)``; output ``(..., N, 2)``.
"""

from __future__ import annotations

from typing import Callable

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from resp_env.names import DESIRED_POLICIES  # the one spelling of the names

# Yaw rates beyond this (rad/s) are clipped in ``free_flow``: the recorded yaw of a near-stationary car is noisy.
FREE_FLOW_MAX_YAW_RATE = 0.8


class DesiredContext(eqx.Module):
    """What a desired policy may know beyond the current state.

    - ``desired_speed (..., N)``: target speed for ``linear_feedback`` / ``free_flow`` (m/s).
    - ``heading (..., N)``: direction (rad) the agent wants to travel (its route tangent, or its yaw).
    - ``recent_accel (..., N, 2)``: its recent acceleration, for ``constant_acceleration``.
    - ``yaw_rate (..., N)``: its recent yaw rate (rad/s), for ``constant_turn_rate``.
    """

    desired_speed: Float[Array, "... N"]
    heading: Float[Array, "... N"]
    recent_accel: Float[Array, "... N 2"]
    yaw_rate: Float[Array, "... N"]

    @staticmethod
    def from_states(states: Float[Array, "... N 4"], desired_speed: float | Array) -> "DesiredContext":
        """Context for agents with no history: heading along velocity, no recent acceleration or turning."""
        heading = jnp.arctan2(states[..., 3], states[..., 2])
        zeros = jnp.zeros(states.shape[:-1], states.dtype)
        return DesiredContext(
            desired_speed=jnp.broadcast_to(jnp.asarray(desired_speed, states.dtype), zeros.shape),
            heading=heading,
            recent_accel=jnp.zeros(states.shape[:-1] + (2,), states.dtype),
            yaw_rate=zeros,
        )


def linear_feedback(states: Array, ctx: DesiredContext, gain: float = 0.5) -> Array:
    """The paper's policy: ``u = k (v_des * [cos heading, sin heading] - v)``, k in 1/s."""
    direction = jnp.stack([jnp.cos(ctx.heading), jnp.sin(ctx.heading)], axis=-1)
    return gain * (ctx.desired_speed[..., None] * direction - states[..., 2:])


def constant_velocity(states: Array, ctx: DesiredContext, gain: float = 0.5) -> Array:
    """``u = 0``."""
    return jnp.zeros_like(states[..., 2:])


def constant_acceleration(states: Array, ctx: DesiredContext, gain: float = 0.5) -> Array:
    """Keep the recent acceleration."""
    return ctx.recent_accel.astype(states.dtype)


def constant_turn_rate(states: Array, ctx: DesiredContext, gain: float = 0.5) -> Array:
    """Constant turn rate and speed: the centripetal acceleration ``omega x v = omega [-vy, vx]``."""
    vel = states[..., 2:]
    return ctx.yaw_rate[..., None] * jnp.stack([-vel[..., 1], vel[..., 0]], axis=-1)


def free_flow(states: Array, ctx: DesiredContext, gain: float = 0.5) -> Array:
    """What the agent would do with the road to itself: track the free-flow speed of the road at its position
    (``ctx.desired_speed``, from a ``resp_env.free_flow.FreeFlowProfile``) along its heading, and keep turning at
    its current yaw rate: ``u = k (v_free [cos psi, sin psi] - v) + omega [-vy, vx]`` (omega clipped to
    ``FREE_FLOW_MAX_YAW_RATE``). It never reads ``recent_accel``: its own braking is not part of u_des."""
    omega = jnp.clip(ctx.yaw_rate, -FREE_FLOW_MAX_YAW_RATE, FREE_FLOW_MAX_YAW_RATE)
    vel = states[..., 2:]
    return linear_feedback(states, ctx, gain) + omega[..., None] * jnp.stack([-vel[..., 1], vel[..., 0]], axis=-1)


_POLICIES: dict[str, Callable[..., Array]] = {
    "linear_feedback": linear_feedback,
    "constant_velocity": constant_velocity,
    "constant_acceleration": constant_acceleration,
    "constant_turn_rate": constant_turn_rate,
    "free_flow": free_flow,
}


def desired_control(name: str, states: Array, ctx: DesiredContext, gain: float = 0.5) -> Float[Array, "... N 2"]:
    """Dispatch a desired policy by name (resolved at trace time)."""
    try:
        policy = _POLICIES[name]
    except KeyError:
        raise ValueError(f"unknown desired policy {name!r}; choose one of {', '.join(DESIRED_POLICIES)}") from None
    return policy(states, ctx, gain)
