"""The paper's corridor: agents approach each other head-on along x in a narrow corridor.

Agents come from both ends: by default they alternate (even slots start at ``x < 0`` heading +x, odd slots at
``x > 0`` heading -x); ``n_left`` instead puts the first ``n_left`` slots on the left end and the rest on the
right. Agents on the same end queue ``spacing`` apart. A small lateral offset gives the pair constraint a
well-defined normal. Queued agents start ``spacing`` behind the first agent of their end. Each agent's desired
control is a constant acceleration drawn per scene (the paper's "constant acceleration" desired policy); its route
runs from its start to the exit at the far end. With two agents this is the scene of the synthetic experiment.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from resp_env.desired import DesiredPolicy
from resp_env.env_types import EnvParams
from resp_env.gamma_sampler import GammaSampler
from resp_env.types import Scene
from scenarios.base import Scenario


class CorridorConfig(eqx.Module):
    """Sampling ranges of the corridor scene (all static).

    ``n_left``: agents starting on the left end (None: alternate ends by slot parity).
    """

    n_agents: int = eqx.field(static=True, default=2)
    half_length: tuple[float, float] = eqx.field(static=True, default=(2.0, 8.0))
    lateral: float = eqx.field(static=True, default=0.3)
    speed: tuple[float, float] = eqx.field(static=True, default=(0.5, 2.0))
    accel: tuple[float, float] = eqx.field(static=True, default=(0.0, 1.0))
    radius: float = eqx.field(static=True, default=0.5)
    spacing: float = eqx.field(static=True, default=2.5)
    exit_x: float = eqx.field(static=True, default=12.0)
    n_left: int | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.n_agents < 1:
            raise ValueError(f"corridor needs n_agents >= 1, got {self.n_agents}")
        if self.n_left is not None and not 0 <= self.n_left <= self.n_agents:
            raise ValueError(f"n_left must be in [0, n_agents={self.n_agents}], got {self.n_left}")


def corridor_scene(key: jax.Array, config: CorridorConfig = CorridorConfig()) -> Scene:
    """Sample one corridor scene of ``config.n_agents`` agents (all present)."""
    n = config.n_agents
    k_x, k_y, k_v, k_a = jax.random.split(key, 4)
    slots = jnp.arange(n)
    if config.n_left is None:
        direction = jnp.where(slots % 2 == 0, 1.0, -1.0)  # +1 moves towards +x
    else:
        direction = jnp.where(slots < config.n_left, 1.0, -1.0)
    # Rank = how many earlier slots start on the same end (agents queue behind each other).
    same_end_before = (direction[None, :] == direction[:, None]) & (slots[None, :] < slots[:, None])
    rank = jnp.sum(same_end_before, axis=1)
    start = jax.random.uniform(k_x, (n,), minval=config.half_length[0], maxval=config.half_length[1])
    # Queued agents sit exactly ``spacing`` apart behind the first agent of their end (their own draw is unused),
    # so queues never start overlapping.
    lead = jnp.argmax(direction[None, :] == direction[:, None], axis=1)
    px = -direction * (start[lead] + rank * config.spacing)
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


class CorridorScenario(Scenario):
    """Registered scenario ``corridor``: ``scenario(key) -> Scene`` plus its default env parameters."""

    config: CorridorConfig = eqx.field(static=True, default=CorridorConfig())
    name: str = eqx.field(static=True, default="corridor")

    @property
    def max_agents(self) -> int:
        return self.config.n_agents

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """Drawing window ``(xmin, xmax, ymin, ymax)`` (m)."""
        x = self.config.exit_x + 1.0
        return (-x, x, -0.5 * x, 0.5 * x)

    def __call__(self, key: jax.Array) -> Scene:
        return corridor_scene(key, self.config)

    def default_params(self, **overrides) -> EnvParams:
        """Env parameters for this scene: the paper's constant-acceleration desired policy, one slot per agent,
        time for the slowest agent to cross (``overrides`` replace any field)."""
        gamma = GammaSampler(kind="corridor_bimodal") if self.config.n_agents >= 2 else GammaSampler()
        return self.params_with(overrides, desired=DesiredPolicy("constant_acceleration"), horizon=150, gamma=gamma)
