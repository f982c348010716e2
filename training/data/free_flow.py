"""Fitting the ``free_flow`` desired policy on a recording's TRAINING split, and applying it to scene samples.

Free-flow rows: rows of the training split at which, from frame T to T + ``horizon``, no other agent (pedestrians
included, among the scene's nearest ``n_max - 1``) is closer than ``near_m`` or ahead of the driver in its lane
corridor (``FreeFlowConfig``); a row whose window leaves the track's observed run is not free. Those are the rows
where nothing but the road shapes what the driver does: a crossing car, a leader or a queue blocks the corridor.

Fit (``fit_free_flow``): the per-(cell, heading-bin) median speed of the free-flow rows (``resp_env.free_flow``);
the fallback's global median speed and lateral-acceleration limit (90th percentile of ``|yaw_rate| * v``, at
least ``MIN_LAT_ACCEL``); then,
for each lookahead in ``LOOKAHEADS_S``, the least-squares gain k of the longitudinal control along the heading
``a_long = k (v_free - v_long)`` on the free-flow rows, keeping the lookahead with the smallest error. The record
``fit`` holds the counts and the longitudinal RMSE against constant velocity (``a = 0``) on the same rows.

Why not the lanelet maps: a map gives lanes and (sometimes) speed limits, not the speed drivers keep through a
turn or before a stop line, and roundabout_b and the intersections we do not have come without one; the
training-split profile works wherever there is a training split, so it is the one estimator (a map-based
variant is future work, see docs/results.md).
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from resp_env.desired import FREE_FLOW_MAX_YAW_RATE
from resp_env.features import wrap_angle
from resp_env.free_flow import MIN_LAT_ACCEL, FreeFlowProfile, heading_bin
from resp_env.sample import SceneSample
from training.data.track_schema import FRAME_S as DT



class SceneSet(Protocol):
    """What the fit reads of a ``training.data.scenes.SceneSet`` (a protocol: scenes imports this module, so this
    module does not import scenes back, not even for its type)."""

    table: dict
    scene_rows: np.ndarray

    def indices(self, split: str | None = None) -> np.ndarray: ...

LOOKAHEADS_S = (0.0, 0.5, 1.0, 2.0)
GAIN_RANGE = (0.05, 3.0)


@dataclasses.dataclass(frozen=True)
class FreeFlowConfig:
    """``cell_m``: grid cell (m); ``heading_bins``: direction bins; ``min_count``: free-flow rows a cell needs;
    free flow: over frames T..T+``horizon`` no other agent closer than ``near_m`` nor ahead (``0 < lon <
    ahead_m``, ``|lat| < corridor_m`` in the row's heading frame)."""

    cell_m: float = 4.0
    heading_bins: int = 8
    min_count: int = 5
    near_m: float = 6.0
    ahead_m: float = 30.0
    corridor_m: float = 3.0
    horizon: int = 30


def row_yaw_rate(scene_set: SceneSet, window: int) -> np.ndarray:
    """Causal yaw rate per row ``(R,)`` (rad/s): the heading change over the last ``window`` frames of the run."""
    table = scene_set.table
    out = np.zeros(table.n_rows)
    for start, stop in zip(*table.runs()):
        psi = table.psi[start:stop]
        idx = np.arange(len(psi))
        back = np.maximum(idx - window, 0)
        steps = np.maximum(idx - back, 1)
        out[start:stop] = np.where(idx > back, wrap_angle(psi - psi[back]) / (steps * DT), 0.0)
    return out


def blocked_rows(scene_set: SceneSet, config: FreeFlowConfig) -> np.ndarray:
    """Rows ``(R,)`` bool whose scene at that frame has another agent closer than ``near_m``, or ahead within
    ``ahead_m`` in a corridor of half-width ``corridor_m`` along the row's heading (among its ``n_max - 1`` nearest
    agents); rows that are no scene's ego count as blocked (unknown)."""
    table = scene_set.table
    rows = scene_set.scene_rows
    ego, others = rows[:, 0], rows[:, 1:]
    blocked = np.ones(table.n_rows, bool)
    dx = table.x[np.maximum(others, 0)] - table.x[ego][:, None]
    dy = table.y[np.maximum(others, 0)] - table.y[ego][:, None]
    cos, sin = np.cos(table.psi[ego])[:, None], np.sin(table.psi[ego])[:, None]
    lon, lat = cos * dx + sin * dy, -sin * dx + cos * dy
    near = np.hypot(dx, dy) < config.near_m
    ahead = (lon > 0) & (lon < config.ahead_m) & (np.abs(lat) < config.corridor_m)
    blocked[ego] = np.any((others >= 0) & (near | ahead), axis=1)
    return blocked


def free_flow_rows(scene_set: SceneSet, config: FreeFlowConfig, split: str = "train") -> np.ndarray:
    """Rows ``(R,)`` bool that are free flow (module docstring) and are the ego of a scene of ``split`` (the fit
    uses ``"train"`` only; ``"test"`` selects the free-flow test scenes for evaluation)."""
    table = scene_set.table
    blocked = blocked_rows(scene_set, config)
    train = np.zeros(table.n_rows, bool)
    train[scene_set.scene_rows[scene_set.indices(split), 0]] = True
    free = np.zeros(table.n_rows, bool)
    for start, stop in zip(*table.runs()):
        b = blocked[start:stop]
        n = len(b)
        any_blocked = b.copy()
        for k in range(1, config.horizon + 1):
            shifted = np.ones(n, bool)  # past the run's end: unknown, so not free
            if k < n:
                shifted[:n - k] = b[k:]
            any_blocked |= shifted
        free[start:stop] = ~any_blocked
    return free & train


def fit_free_flow(scene_set: SceneSet, config: FreeFlowConfig = FreeFlowConfig()) -> FreeFlowProfile:
    """The ``FreeFlowProfile`` of ``scene_set``'s training split (module docstring)."""
    table = scene_set.table
    free = free_flow_rows(scene_set, config)
    if free.sum() < config.min_count:
        raise ValueError(f"only {int(free.sum())} free-flow training rows (need {config.min_count}); "
                         f"relax the free-flow rule ({config})")
    xy = np.stack([table.x, table.y], -1)[free]
    psi = table.psi[free]
    vel = np.stack([table.vx, table.vy], -1)[free]
    speed = np.hypot(vel[:, 0], vel[:, 1])
    control = scene_set.control[free]
    yaw_rate = np.clip(row_yaw_rate(scene_set, scene_set.config.recent_window)[free],
                       -FREE_FLOW_MAX_YAW_RATE, FREE_FLOW_MAX_YAW_RATE)
    origin = xy.min(0) - config.cell_m
    idx = np.floor((xy - origin) / config.cell_m).astype(np.int64)
    shape = tuple(idx.max(0) + 2) + (config.heading_bins,)
    flat = np.ravel_multi_index((idx[:, 0], idx[:, 1], heading_bin(psi, config.heading_bins)), shape)
    speeds = np.full(int(np.prod(shape)), np.nan)
    order = np.argsort(flat, kind="stable")
    cells, first, counts = np.unique(flat[order], return_index=True, return_counts=True)
    for cell, lo, count in zip(cells, first, counts):
        if count >= config.min_count:
            speeds[cell] = np.median(speed[order[lo:lo + count]])
    speeds = speeds.reshape(shape)
    moving = speed > 2.0
    lat = np.abs(yaw_rate * speed)[moving]
    base = FreeFlowProfile(origin=(float(origin[0]), float(origin[1])), cell_m=config.cell_m,
                           heading_bins=config.heading_bins, speeds=speeds, global_speed=float(np.median(speed)),
                           lat_accel_max=max(float(np.percentile(lat, 90)) if lat.size else 0.0, MIN_LAT_ACCEL), gain=0.5, lookahead_s=0.0)
    direction = np.stack([np.cos(psi), np.sin(psi)], -1)
    a_long = np.sum(control * direction, -1)
    v_long = np.sum(vel * direction, -1)
    trials = []
    for lookahead in LOOKAHEADS_S:
        candidate = dataclasses.replace(base, lookahead_s=lookahead)
        dv = candidate.desired_speed(xy, psi, speed, yaw_rate) - v_long
        gain = float(np.clip(np.sum(a_long * dv) / max(np.sum(dv * dv), 1e-9), *GAIN_RANGE))
        rmse = float(np.sqrt(np.mean((a_long - gain * dv) ** 2)))
        trials.append((rmse, lookahead, gain))
    rmse, lookahead, gain = min(trials)
    fit = {"free_flow_rows": int(free.sum()), "train_rows": int((scene_set.split == 0).sum()),
           "cells_known": int(np.isfinite(speeds).sum()), "config": dataclasses.asdict(config),
           "long_rmse": rmse, "long_rmse_constant_velocity": float(np.sqrt(np.mean(a_long**2))),
           "trials": [{"lookahead_s": la, "gain": g, "long_rmse": r} for r, la, g in trials]}
    return dataclasses.replace(base, lookahead_s=lookahead, gain=gain, fit=fit)


def free_flow_speeds(profile: FreeFlowProfile, samples: SceneSample) -> np.ndarray:
    """``desired_speed (S, N)`` of every present agent of batched samples (each scene's ego frame -> world)."""
    states = np.asarray(samples.states, np.float64)
    yaw = np.asarray(samples.ego_yaw, np.float64)[:, None]
    cos, sin = np.cos(yaw), np.sin(yaw)
    x, y = states[..., 0], states[..., 1]
    origin = np.asarray(samples.ego_origin, np.float64)
    world = np.stack([cos * x - sin * y, sin * x + cos * y], -1) + origin[:, None, :]
    heading = np.asarray(samples.desired.heading, np.float64) + yaw
    speed = np.hypot(states[..., 2], states[..., 3])
    yaw_rate = np.clip(np.asarray(samples.desired.yaw_rate, np.float64), -FREE_FLOW_MAX_YAW_RATE, FREE_FLOW_MAX_YAW_RATE)
    v = profile.desired_speed(world, heading, speed, yaw_rate)
    return np.where(np.asarray(samples.present), v, 0.0).astype(np.float32)


def jax_tree(tree):
    import jax
    import jax.numpy as jnp

    return jax.tree_util.tree_map(jnp.asarray, tree)
