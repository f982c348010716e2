"""The paper's corridor: agents approach each other head-on along x in a narrow corridor.

Agents alternate ends: even slots start at ``x < 0`` heading +x, odd slots at ``x > 0`` heading -x, with a small
lateral offset so the pair constraint has a well-defined normal. Each agent's desired control is a constant
acceleration drawn per scene (the paper's "constant acceleration" desired policy). With two agents this is the
scene of the synthetic experiment.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from resp_env.types import Scene


class CorridorConfig(eqx.Module):
    """Sampling ranges of the corridor scene (all static)."""

    n_agents: int = eqx.field(static=True, default=2)
    half_length: tuple[float, float] = eqx.field(static=True, default=(2.0, 8.0))
    lateral: float = eqx.field(static=True, default=0.3)
    speed: tuple[float, float] = eqx.field(static=True, default=(0.5, 2.0))
    accel: tuple[float, float] = eqx.field(static=True, default=(0.0, 1.0))
    radius: float = eqx.field(static=True, default=0.5)
    spacing: float = eqx.field(static=True, default=2.5)
    exit_x: float = eqx.field(static=True, default=12.0)


def corridor_scene(key: jax.Array, config: CorridorConfig = CorridorConfig()) -> Scene:
    """Sample one corridor scene of ``config.n_agents`` agents (all present)."""
    n = config.n_agents
    k_x, k_y, k_v, k_a = jax.random.split(key, 4)
    direction = jnp.where(jnp.arange(n) % 2 == 0, 1.0, -1.0)  # +1 moves towards +x
    rank = jnp.arange(n) // 2  # agents queued behind each other on the same end
    start = jax.random.uniform(k_x, (n,), minval=config.half_length[0], maxval=config.half_length[1])
    px = -direction * (start + rank * config.spacing)
    py = jax.random.uniform(k_y, (n,), minval=-config.lateral, maxval=config.lateral)
    speed = jax.random.uniform(k_v, (n,), minval=config.speed[0], maxval=config.speed[1])
    accel = jax.random.uniform(k_a, (n,), minval=config.accel[0], maxval=config.accel[1])
    states = jnp.stack([px, py, direction * speed, jnp.zeros(n)], axis=-1)
    goal = jnp.stack([direction * config.exit_x, py], axis=-1)
    route = jnp.stack([states[:, :2], goal], axis=1)
    return Scene(
        states=states,
        present=jnp.ones(n, bool),
        radii=jnp.full((n,), config.radius),
        route=route,
        desired_speed=jnp.full((n,), config.speed[1]),
        u_des=jnp.stack([direction * accel, jnp.zeros(n)], axis=-1),
        agent_id=jnp.arange(n, dtype=jnp.int32),
    )
