"""A highway on-ramp merge: a ramp joins a one-lane main road from the right, and both streams share the road after
the merge point, so merging conflicts (two paths meeting) and following conflicts (one path after it) meet.

Geometry (m): the main road runs along the x axis (heading +x, lane centre y = 0); the ramp arrives from the
right (right-hand traffic) at ``ramp_angle`` degrees below the road and meets it at the merge point, the origin.
Entries are numbered 0 = main road, 1 = ramp; each enters ``arm_length`` from the merge point along its road,
and every route is ``[entry, merge point, exit]`` with the exit ``exit_length`` along the road after the merge.
Arrivals (``scenarios.entries``): Poisson per entry at ``arrival_rate`` per second by default, each entry clear of
agents within ``spawn_clearance``.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from resp_env.desired import DesiredPolicy
from resp_env.env_types import ArrivalProcess, EnvParams, EnvState
from resp_env.gamma_sampler import GammaSampler
from resp_env.types import Scene
from scenarios.base import Scenario
from scenarios.entries import agents_on_routes, arriving, check_arrival_process, with_empty_slots

N_ENTRIES = 2  # 0 = main road, 1 = ramp
CBF_KIND = "conflict_point"  # default_params: who merges first follows gamma


class MergeConfig(eqx.Module):
    """Geometry, traffic and arrival settings of the merge (all static)."""

    max_agents: int = eqx.field(static=True, default=8)
    n_initial: int = eqx.field(static=True, default=4)
    arm_length: float = eqx.field(static=True, default=30.0)
    exit_length: float = eqx.field(static=True, default=30.0)
    ramp_angle: float = eqx.field(static=True, default=25.0)
    radius: float = eqx.field(static=True, default=1.0)
    speed: tuple[float, float] = eqx.field(static=True, default=(3.0, 5.0))
    entry_speed_fraction: float = eqx.field(static=True, default=1.0)
    initial_distance: tuple[float, float] = eqx.field(static=True, default=(8.0, 20.0))
    arrival_process: str = eqx.field(static=True, default="poisson")
    arrival_rate: float = eqx.field(static=True, default=0.2)
    arrival_period: float = eqx.field(static=True, default=8.0)
    spawn_clearance: float = eqx.field(static=True, default=10.0)

    def __check_init__(self):
        check_arrival_process(self.arrival_process)
        if self.n_initial > self.max_agents:
            raise ValueError(f"n_initial={self.n_initial} exceeds max_agents={self.max_agents}")
        if not 0.0 < self.ramp_angle < 90.0:
            raise ValueError(f"ramp_angle must be in (0, 90) degrees, got {self.ramp_angle}")
        if not 0.0 < self.entry_speed_fraction <= 1.0:
            raise ValueError(f"entry_speed_fraction must be in (0, 1], got {self.entry_speed_fraction}")
        queue_end = self.initial_distance[1] + (-(-self.n_initial // N_ENTRIES) - 1) * self.spawn_clearance
        if not 0.0 < self.initial_distance[0] <= self.initial_distance[1] or queue_end > self.arm_length:
            raise ValueError("need 0 < initial_distance[0] <= initial_distance[1] and every initial agent on its road "
                             f"(the last queued one starts {queue_end} m out, arm_length {self.arm_length})")


def route_table(config: MergeConfig) -> np.ndarray:
    """Both routes, ``(N_ENTRIES, 3, 2)``: entry, merge point, exit (module docstring)."""
    angle = np.deg2rad(config.ramp_angle)
    exit_point = [config.exit_length, 0.0]
    main = [[-config.arm_length, 0.0], [0.0, 0.0], exit_point]
    ramp = [[-config.arm_length * np.cos(angle), -config.arm_length * np.sin(angle)], [0.0, 0.0], exit_point]
    return np.asarray([main, ramp], np.float32)


def _agents_on_entries(key: jax.Array, config: MergeConfig, entries: jnp.ndarray, distance: jnp.ndarray) -> Scene:
    """Agents on ``entries (M,)`` at ``distance (M,)`` before the merge point, heading in."""
    return agents_on_routes(key, jnp.asarray(route_table(config))[entries], distance, config.radius, config.speed,
                            config.entry_speed_fraction)


def merge_scene(key: jax.Array, config: MergeConfig = MergeConfig()) -> Scene:
    """Initial scene: ``n_initial`` agents alternating main road / ramp (queued ``spawn_clearance`` apart further
    out), in ``max_agents`` slots (the rest empty, for arrivals)."""
    k_d, k_agents = jax.random.split(key)
    slots = jnp.arange(config.n_initial)
    entries, queue = slots % N_ENTRIES, slots // N_ENTRIES
    lo, hi = config.initial_distance
    distance = jax.random.uniform(k_d, (N_ENTRIES,), minval=lo, maxval=hi)[entries] + queue * config.spawn_clearance
    return with_empty_slots(_agents_on_entries(k_agents, config, entries, distance), config.max_agents)


class MergeArrivals(ArrivalProcess):
    """One candidate per entry per step, entering at ``arm_length`` (module docstring)."""

    config: MergeConfig = eqx.field(static=True, default=MergeConfig())
    max_per_step: int = eqx.field(static=True, default=N_ENTRIES)

    def __call__(self, key: jax.Array, state: EnvState, params: EnvParams) -> Scene:
        config = self.config
        k_when, k_agents = jax.random.split(key)
        cand = _agents_on_entries(k_agents, config, jnp.arange(N_ENTRIES), jnp.full((N_ENTRIES,), config.arm_length))
        return arriving(k_when, cand, state, params, config.arrival_process, config.arrival_rate,
                        config.arrival_period, config.spawn_clearance)


class MergeScenario(Scenario):
    """Registered scenario ``merge``: ``scenario(key) -> Scene``, its arrival process and default params."""

    config: MergeConfig = eqx.field(static=True, default=MergeConfig())
    name: str = eqx.field(static=True, default="merge")

    @property
    def max_agents(self) -> int:
        return self.config.max_agents

    @property
    def arrivals(self) -> MergeArrivals | None:
        return None if self.config.arrival_process == "none" else MergeArrivals(config=self.config)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        ramp_depth = self.config.arm_length * np.sin(np.deg2rad(self.config.ramp_angle))
        return (-self.config.arm_length - 2.0, self.config.exit_length + 2.0, -ramp_depth - 2.0, 0.5 * ramp_depth + 2.0)

    def __call__(self, key: jax.Array) -> Scene:
        return merge_scene(key, self.config)

    def default_params(self, **overrides) -> EnvParams:
        """Linear feedback to the desired speed along the route (as the intersection), uniform gamma, this
        scenario's arrivals, and the ``conflict_point`` kind: its order rule makes the higher gamma merge first
        (two-agent merges with arrival gaps under 1 s and gamma ratios 10-100: the higher gamma first in every
        world, the ``distance`` kind in about half; ``python bench/crossing_order.py --scenario merge``). At N
        agents it leans on the slack where a ramp agent and a main-road agent reach the merge together (a few
        fallback steps in 256 x 50 s episodes, 0 collisions; docs/results.md, "The merge")."""
        base = EnvParams().filter
        return self.params_with(overrides, desired=DesiredPolicy("linear_feedback", 1.0), horizon=300,
                                gamma=GammaSampler(kind="uniform", low=0.1, high=1.0),
                                filter=dataclasses.replace(base, cbf=dataclasses.replace(base.cbf, kind=CBF_KIND)))
