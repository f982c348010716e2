"""The per-agent reward of the simulator (weights in ``RewardWeights``).

    r_i = w_progress * (v_i' . t_i) dt                 progress towards the current waypoint (m)
        - w_deviation * |u_safe_i - u_des_i|^2 dt      how much the filter overrode the desired control
        - w_collision * collided_i                     overlap with another agent after the move
        + w_arrival * arrived_i                        passed the exit this step

``v_i'`` is the velocity after the step and ``t_i`` the unit direction towards the waypoint the agent headed to.
Slots without an agent get 0. With ``RewardWeights.shared`` (the cooperative option) every present agent gets
the mean of the present agents' ``r_i``.

Incentive to know about: under the per-agent reward the least responsible action (the largest gamma, which
makes the agent's own deviation costliest, so the partners yield) maximises the agent's own return when the
others keep their gamma; the shared reward scores the team instead.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from resp_env.env_types import RewardWeights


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
) -> Float[Array, "N"]:
    """Rewards ``(N,)`` of the agents present at the start of the step."""
    direction = jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1)
    progress = jnp.sum(new_velocity * direction, axis=-1) * dt
    deviation = jnp.sum((u_safe - u_des) ** 2, axis=-1) * dt
    reward = (
        weights.progress * progress
        - weights.deviation * deviation
        - weights.collision * collided.astype(u_safe.dtype)
        + weights.arrival * arrived.astype(u_safe.dtype)
    )
    reward = jnp.where(present, reward, 0.0)
    if weights.shared:
        team = jnp.sum(reward) / jnp.maximum(jnp.sum(present), 1)
        reward = jnp.where(present, team, 0.0)
    return reward
