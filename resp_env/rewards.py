"""The per-agent reward of the simulator (weights in ``RewardWeights``).

    r_i = w_progress * (v_i' . t_i) dt                 progress towards the current waypoint (m)
        - w_deviation * |u_safe_i - u_des_i|^2 dt      how much the filter overrode the desired control
        - w_collision * collided_i                     overlap with another agent after the move
        + w_arrival * arrived_i                        passed the exit this step

``v_i'`` is the velocity after the step and ``t_i`` the unit direction towards the waypoint the agent headed to.
Slots without an agent get 0. With ``RewardWeights.shared`` (the cooperative option) every present agent gets
the mean of the present agents' ``r_i``. With ``RewardWeights.priority_weighted`` (the priority task; it implies
a shared reward) progress is measured against the agent's desired speed, so it is the time the agent lost, and
every present agent gets the team's priority-weighted sum

    d_i = ((v_i' . t_i) / max(v_des_i, V_MIN) - 1) dt       normalised progress: minus the seconds lost this step
    r_i = w_progress * d_i - w_deviation * |u_safe_i - u_des_i|^2 dt - w_collision * collided_i + w_arrival * arrived_i
    R   = sum_i p_i r_i                                      over the present agents, p_i = EnvState.priority

so every second an urgent agent waits costs ``p_i`` times a normal agent's second (a value of time), and its
arrival and collisions count ``p_i`` times too. Letting the urgent agent through first raises R, and a
responsibility policy can do that only by reading the priorities. Measured against the desired speed, an agent
that dawdles gains nothing by staying longer in the episode.

Incentive to know about: under the per-agent reward the least responsible action (the largest gamma, which
makes the agent's own deviation costliest, so the partners yield) maximises the agent's own return when the
others keep their gamma; the shared reward scores the team instead.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from resp_env.env_types import RewardWeights

V_MIN = 0.5
"""m/s: the smallest desired speed that normalises progress (an agent whose desired speed is ~0 loses no time)."""


def compute_rewards(
    new_velocity: Float[Array, "N 2"],
    heading: Float[Array, "N"],
    u_safe: Float[Array, "N 2"],
    u_des: Float[Array, "N 2"],
    collided: Bool[Array, "N"],
    arrived: Bool[Array, "N"],
    present: Bool[Array, "N"],
    weights: RewardWeights,
    dt: float,
    priority: Float[Array, "N"] | None = None,
    desired_speed: Float[Array, "N"] | None = None,
) -> Float[Array, "N"]:
    """Rewards ``(N,)`` of the agents present at the start of the step (``priority (N,)`` and ``desired_speed (N,)``:
    used with ``weights.priority_weighted``)."""
    direction = jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1)
    progress = jnp.sum(new_velocity * direction, axis=-1) * dt
    if weights.priority_weighted:
        if priority is None or desired_speed is None:
            raise ValueError("priority_weighted rewards need the agents' priorities and desired speeds")
        progress = progress / jnp.maximum(desired_speed, V_MIN) - dt
    deviation = jnp.sum((u_safe - u_des) ** 2, axis=-1) * dt
    reward = (
        weights.progress * progress
        - weights.deviation * deviation
        - weights.collision * collided.astype(u_safe.dtype)
        + weights.arrival * arrived.astype(u_safe.dtype)
    )
    reward = jnp.where(present, reward, 0.0)
    if weights.priority_weighted:
        team = jnp.sum(jnp.where(present, priority, 0.0) * reward)
        return jnp.where(present, team, 0.0)
    if weights.shared:
        team = jnp.sum(reward) / jnp.maximum(jnp.sum(present), 1)
        reward = jnp.where(present, team, 0.0)
    return reward
