"""Agents that enter on routes: where an entering agent starts, and when arrivals enter (shared by the route-based
scenarios, ``scenarios.intersection`` and ``scenarios.merge``).

An entry is the first segment of a route: an agent enters ``back`` metres before the route's waypoint 1, heading
along the segment, at ``entry_speed_fraction`` of a desired speed drawn uniformly from ``speed``. Arrival
processes (``ARRIVAL_PROCESSES``): ``"poisson"`` (each entry independently, rate ``arrival_rate`` per second:
probability ``1 - exp(-rate dt)`` per step), ``"periodic"`` (one agent per entry every ``arrival_period`` seconds,
entries phase-shifted evenly over the period) and ``"none"``. A candidate enters only if no present agent is
within ``spawn_clearance`` of its entry point (and, in the env, a slot is free).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from resp_env.env_types import EnvParams, EnvState
from resp_env.types import Scene

ARRIVAL_PROCESSES = ("poisson", "periodic", "none")


def check_arrival_process(process: str) -> None:
    if process not in ARRIVAL_PROCESSES:
        raise ValueError(f"unknown arrival_process {process!r}; choose one of {', '.join(ARRIVAL_PROCESSES)}")


def agents_on_routes(key: jax.Array, route: Float[Array, "M W 2"], back: Float[Array, "M"], radius: float,
                     speed: tuple[float, float], entry_speed_fraction: float) -> Scene:
    """``M`` agents entering on ``route``, each ``back`` metres before its waypoint 1 (the route's first point is
    moved there), with desired speeds drawn from ``speed`` (module docstring)."""
    m = route.shape[0]
    desired = jax.random.uniform(key, (m,), minval=speed[0], maxval=speed[1])
    inward = (route[:, 1] - route[:, 0]) / jnp.linalg.norm(route[:, 1] - route[:, 0], axis=-1, keepdims=True)
    position = route[:, 1] - inward * back[:, None]
    route = route.at[:, 0].set(position)
    states = jnp.concatenate([position, inward * (entry_speed_fraction * desired)[:, None]], axis=-1)
    return Scene(
        states=states,
        present=jnp.ones(m, bool),
        radii=jnp.full((m,), radius),
        route=route,
        desired_speed=desired,
        u_des=jnp.zeros((m, 2)),
        agent_id=jnp.arange(m, dtype=jnp.int32),
    )


def with_empty_slots(initial: Scene, n_slots: int) -> Scene:
    """``initial``'s agents (ids 0..M-1) in the first of ``n_slots`` slots, the rest empty (for arrivals)."""
    m, w = initial.route.shape[:2]
    extra = n_slots - m
    return Scene(
        states=jnp.concatenate([initial.states, jnp.zeros((extra, 4))]),
        present=jnp.concatenate([initial.present, jnp.zeros(extra, bool)]),
        radii=jnp.concatenate([initial.radii, jnp.zeros(extra)]),
        route=jnp.concatenate([initial.route, jnp.zeros((extra, w, 2))]),
        desired_speed=jnp.concatenate([initial.desired_speed, jnp.zeros(extra)]),
        u_des=jnp.zeros((n_slots, 2)),
        agent_id=jnp.concatenate([jnp.arange(m, dtype=jnp.int32), jnp.full((extra,), -1, jnp.int32)]),
    )


def arriving(key: jax.Array, candidates: Scene, state: EnvState, params: EnvParams, process: str, rate: float,
             period_s: float, clearance: float) -> Scene:
    """``candidates`` (one per entry, ``(E, ...)``) with ``present`` set where the arrival process brings one in
    this step and its entry point is clear (module docstring)."""
    n_entries = candidates.states.shape[0]
    if process == "poisson":
        wants = jax.random.bernoulli(key, 1.0 - np.exp(-rate * params.dt), (n_entries,))
    elif process == "periodic":
        period = max(int(round(period_s / params.dt)), 1)
        phase = (jnp.arange(n_entries) * period) // n_entries
        wants = (state.time % period) == phase
    else:
        wants = jnp.zeros(n_entries, bool)
    gap = jnp.linalg.norm(candidates.states[:, None, :2] - state.states[None, :, :2], axis=-1)  # (E, N)
    clear = jnp.all(~state.present[None, :] | (gap >= clearance), axis=1)
    return dataclasses.replace(candidates, present=wants & clear)
