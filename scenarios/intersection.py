"""A 4-way unsignalised intersection with right-hand traffic and a configurable arrival process.

Geometry (m): the roads run along the x and y axes; the conflict box is ``|x|, |y| <= box_half``; each direction
drives ``lane_offset`` to the right of the road's centre line. Arms are numbered by the direction agents enter
from: 0 = west (heading +x), 1 = south (+y), 2 = east (-x), 3 = north (-y). An agent enters at ``arm_length``
from the centre and follows a straight, left or right route (waypoint polyline through the box, quarter-circle
arcs for turns) to the exit ``arm_length`` out on its destination arm.

Routes have ``W = n_arc + 2`` waypoints (entry, stop line .. arc .. box edge, exit); straight routes are padded
by repeating the exit.

Arrival processes (``IntersectionConfig.arrival_process``, ``scenarios.entries``): ``"poisson"`` (each arm
independently, rate ``arrival_rate`` per second), ``"periodic"`` (one agent per arm every ``arrival_period``
seconds, arms phase-shifted by a quarter period) and ``"none"``. An arrival enters only if no agent is within
``spawn_clearance`` of its entry point and a slot is free.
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

ROUTES = ("straight", "left", "right")
N_ARMS = 4
# Rows per agent of the pair-pruned filter: an agent at a 4-way crossing meets its leader, its follower and the
# crossing streams' first cars (docs/filter.md, "Pair pruning").
NEIGHBOURS = 6


class IntersectionConfig(eqx.Module):
    """Geometry, traffic and arrival settings of the intersection (all static)."""

    max_agents: int = eqx.field(static=True, default=8)
    n_initial: int = eqx.field(static=True, default=4)
    arm_length: float = eqx.field(static=True, default=30.0)
    box_half: float = eqx.field(static=True, default=8.0)
    lane_offset: float = eqx.field(static=True, default=2.0)
    radius: float = eqx.field(static=True, default=1.0)
    speed: tuple[float, float] = eqx.field(static=True, default=(3.0, 5.0))
    # An agent enters at this fraction of its desired speed (1: at it). Below 1 every agent accelerates after it
    # enters, which shows its gamma through the paper objective's gain (the synthetic dataset's choice).
    entry_speed_fraction: float = eqx.field(static=True, default=1.0)
    route_probs: tuple[float, float, float] = eqx.field(static=True, default=(0.5, 0.25, 0.25))
    initial_distance: tuple[float, float] = eqx.field(static=True, default=(12.0, 28.0))
    arrival_process: str = eqx.field(static=True, default="poisson")
    arrival_rate: float = eqx.field(static=True, default=0.2)
    arrival_period: float = eqx.field(static=True, default=8.0)
    spawn_clearance: float = eqx.field(static=True, default=10.0)
    n_arc: int = eqx.field(static=True, default=6)

    def __check_init__(self):
        check_arrival_process(self.arrival_process)
        if self.n_initial > self.max_agents:
            raise ValueError(f"n_initial={self.n_initial} exceeds max_agents={self.max_agents}")
        if len(self.route_probs) != 3 or min(self.route_probs) < 0 or sum(self.route_probs) <= 0:
            raise ValueError(f"route_probs must be 3 non-negative weights (straight, left, right), got {self.route_probs}")
        if not 0 < self.lane_offset < self.box_half < self.arm_length:
            raise ValueError("need 0 < lane_offset < box_half < arm_length")
        if not 0.0 < self.entry_speed_fraction <= 1.0:
            raise ValueError(f"entry_speed_fraction must be in (0, 1], got {self.entry_speed_fraction}")
        if self.n_arc < 2:
            raise ValueError(f"n_arc must be >= 2, got {self.n_arc}")


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def route_table(config: IntersectionConfig) -> np.ndarray:
    """All routes, ``(N_ARMS, 3, W, 2)`` indexed ``[arm, route]`` with route order ``ROUTES``."""
    s, o, length, m = config.box_half, config.lane_offset, config.arm_length, config.n_arc
    # Routes of arm 0 (entering from the west, heading +x, lane y = -o); other arms are rotations of these.
    angles_right = np.linspace(np.pi / 2, 0.0, m)  # centre (-s, -s), radius s - o: from (-s, -o) to (-o, -s)
    right_arc = np.stack([-s + (s - o) * np.cos(angles_right), -s + (s - o) * np.sin(angles_right)], -1)
    right = np.concatenate([[[-length, -o]], right_arc, [[-o, -length]]])
    angles_left = np.linspace(-np.pi / 2, 0.0, m)  # centre (-s, s), radius s + o: from (-s, -o) to (o, s)
    left_arc = np.stack([-s + (s + o) * np.cos(angles_left), s + (s + o) * np.sin(angles_left)], -1)
    left = np.concatenate([[[-length, -o]], left_arc, [[o, length]]])
    straight_core = np.array([[-length, -o], [-s, -o], [s, -o], [length, -o]])
    pad = np.repeat(straight_core[-1:], m + 2 - len(straight_core), axis=0)
    straight = np.concatenate([straight_core, pad])
    arm0 = np.stack([straight, left, right])  # (3, W, 2)
    table = np.stack([arm0 @ _rotation(k * np.pi / 2).T for k in range(N_ARMS)])
    return table.astype(np.float32)


def _route_probs(config: IntersectionConfig) -> jnp.ndarray:
    p = np.asarray(config.route_probs, np.float64)
    return jnp.asarray(np.log(p / p.sum() + 1e-30), jnp.float32)


def _agents_on_arms(key: jax.Array, config: IntersectionConfig, arms: jnp.ndarray, distance: jnp.ndarray) -> Scene:
    """Agents on ``arms (M,)`` at ``distance (M,)`` from the centre, heading in, with sampled routes and speeds."""
    k_route, k_speed = jax.random.split(key)
    table = jnp.asarray(route_table(config))
    route_kind = jax.random.categorical(k_route, _route_probs(config), shape=(arms.shape[0],))
    # Waypoint 1 is the stop line, box_half from the centre.
    return agents_on_routes(k_speed, table[arms, route_kind], distance - config.box_half, config.radius,
                            config.speed, config.entry_speed_fraction)


def intersection_scene(key: jax.Array, config: IntersectionConfig = IntersectionConfig()) -> Scene:
    """Initial scene: ``n_initial`` agents spread over the arms (slot i on arm i mod 4, queued further out),
    in ``max_agents`` slots (the rest empty, for arrivals)."""
    k_d, k_agents = jax.random.split(key)
    n0 = config.n_initial
    arms = jnp.arange(n0) % N_ARMS
    queue = jnp.arange(n0) // N_ARMS
    lo, hi = config.initial_distance
    # Queued agents sit exactly spawn_clearance behind the first agent of their arm (slot = arm for the first four).
    distance = jax.random.uniform(k_d, (n0,), minval=lo, maxval=hi)[arms] + queue * config.spawn_clearance
    return with_empty_slots(_agents_on_arms(k_agents, config, arms, distance), config.max_agents)


class IntersectionArrivals(ArrivalProcess):
    """One candidate per arm per step, entering at ``arm_length`` (see the module docstring)."""

    config: IntersectionConfig = eqx.field(static=True, default=IntersectionConfig())
    max_per_step: int = eqx.field(static=True, default=N_ARMS)

    def __call__(self, key: jax.Array, state: EnvState, params: EnvParams) -> Scene:
        config = self.config
        k_when, k_agents = jax.random.split(key)
        cand = _agents_on_arms(k_agents, config, jnp.arange(N_ARMS), jnp.full((N_ARMS,), config.arm_length))
        return arriving(k_when, cand, state, params, config.arrival_process, config.arrival_rate,
                        config.arrival_period, config.spawn_clearance)


class IntersectionScenario(Scenario):
    """Registered scenario ``intersection``: ``scenario(key) -> Scene``, its arrival process and default params."""

    config: IntersectionConfig = eqx.field(static=True, default=IntersectionConfig())
    name: str = eqx.field(static=True, default="intersection")

    @property
    def max_agents(self) -> int:
        return self.config.max_agents

    @property
    def arrivals(self) -> IntersectionArrivals | None:
        if self.config.arrival_process == "none":
            return None
        return IntersectionArrivals(config=self.config)

    @property
    def extent(self) -> tuple[float, float, float, float]:
        x = self.config.arm_length + 2.0
        return (-x, x, -x, x)

    def __call__(self, key: jax.Array) -> Scene:
        return intersection_scene(key, self.config)

    def default_params(self, **overrides) -> EnvParams:
        """Linear feedback to the desired speed along the route, uniform gamma, this scenario's arrivals; the
        filter keeps rows with each agent's ``NEIGHBOURS`` nearest agents (``FilterParams.neighbours``: pruning
        starts above 2 NEIGHBOURS + 1 slots, so the default 8 slots keep every pair)."""
        base = EnvParams().filter
        return self.params_with(overrides, desired=DesiredPolicy("linear_feedback", 1.0), horizon=300,
                               gamma=GammaSampler(kind="uniform", low=0.1, high=1.0),
                               filter=dataclasses.replace(base, neighbours=NEIGHBOURS))
