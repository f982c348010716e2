"""Export simulated rollouts to the INTERACTION layout (test fixtures; replaying simulations with data tools).

Writes ``ROOT/recorded_trackfiles/<scenario>/vehicle_tracks_NNN.csv`` (vehicles: ``track_id, frame_id,
timestamp_ms, [agent_type,] x, y, vx, vy, psi_rad, length, width``) and, when there are pedestrians,
``pedestrian_tracks_NNN.csv`` (``track_id, frame_id, timestamp_ms, [agent_type,] x, y, vx, vy``; ids prefixed with
``P``), at 10 Hz: step t of the rollout is ``frame_id = first_frame + t``, ``timestamp_ms = 100 * frame_id``.
``psi_rad`` is the heading of the velocity (``resp_env.features.heading_from_velocity``: held below 0.2 m/s).
Rows are grouped by track, frames increasing, like the dataset. Files are written atomically.
"""

from __future__ import annotations

import os
from resp_env.atomic import atomic_open
from pathlib import Path
from typing import Sequence

import numpy as np

from resp_env.features import heading_from_velocity
from resp_env.sample import AGENT_TYPE_PEDESTRIAN
from training.data.interaction import FRAME_MS

VEHICLE_TYPE_NAME = "car"
PEDESTRIAN_TYPE_NAME = "pedestrian/bicycle"


def _write_atomic(path: Path, text: str) -> None:
    with atomic_open(path, "w", newline="") as handle:
        handle.write(text)


def export_rollout(
    root: str | Path,
    scenario: str,
    states: np.ndarray,
    present: np.ndarray,
    track_ids: Sequence[int | str],
    lengths: np.ndarray,
    widths: np.ndarray,
    agent_types: np.ndarray,
    *,
    file_number: int = 0,
    first_frame: int = 1,
    include_agent_type: bool = True,
    decimals: int = 6,
) -> list[Path]:
    """Write one rollout as INTERACTION track files; returns the files written.

    ``states (T, N, 4)`` world ``[px, py, vx, vy]`` per step; ``present (T, N)``; ``track_ids (N,)`` integers or
    strings (pedestrian integer ids get a ``P`` prefix); ``lengths, widths (N,)`` (m, vehicles only);
    ``agent_types (N,)`` (0 vehicle, 1 pedestrian/bicycle). ``include_agent_type=False`` writes the older
    release's vehicle layout. Values are written with ``decimals`` decimals (the dataset uses 3).
    """
    states = np.asarray(states, np.float64)
    present = np.asarray(present, bool)
    n_steps, n_agents, _ = states.shape
    if present.shape != (n_steps, n_agents) or len(track_ids) != n_agents:
        raise ValueError(f"present must be (T, N) = {(n_steps, n_agents)} and track_ids (N,), got "
                         f"{present.shape} and {len(track_ids)}")
    agent_types = np.asarray(agent_types)
    psi = heading_from_velocity(states[..., 2:], present)
    scenario_dir = Path(root) / "recorded_trackfiles" / scenario
    fmt = f"{{:.{decimals}f}}"
    vehicle_lines, pedestrian_lines = [], []
    for n in range(n_agents):
        pedestrian = agent_types[n] == AGENT_TYPE_PEDESTRIAN
        tid = track_ids[n]
        tid = f"P{tid}" if pedestrian and not str(tid).startswith("P") else str(tid)
        for t in np.flatnonzero(present[:, n]):
            frame = first_frame + int(t)
            fields = [tid, str(frame), str(frame * FRAME_MS)]
            if include_agent_type or pedestrian:
                fields.append(PEDESTRIAN_TYPE_NAME if pedestrian else VEHICLE_TYPE_NAME)
            fields += [fmt.format(v) for v in states[t, n]]
            if pedestrian:
                pedestrian_lines.append(",".join(fields))
            else:
                fields += [fmt.format(psi[t, n]), fmt.format(lengths[n]), fmt.format(widths[n])]
                vehicle_lines.append(",".join(fields))
    written = []
    vehicle_header = "track_id,frame_id,timestamp_ms," + ("agent_type," if include_agent_type else "") + \
        "x,y,vx,vy,psi_rad,length,width"
    path = scenario_dir / f"vehicle_tracks_{file_number:03d}.csv"
    _write_atomic(path, "\n".join([vehicle_header] + vehicle_lines) + "\n")
    written.append(path)
    if pedestrian_lines:
        path = scenario_dir / f"pedestrian_tracks_{file_number:03d}.csv"
        _write_atomic(path, "\n".join(["track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy"] + pedestrian_lines) + "\n")
        written.append(path)
    return written


def filtered_rollout(
    initial_states: np.ndarray,
    gamma: np.ndarray,
    radii: np.ndarray,
    n_steps: int,
    *,
    present: np.ndarray | None = None,
    desired_policy: str = "linear_feedback",
    desired_speed: float = 8.0,
    dt: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """A small closed-loop rollout through the responsibility filter (fixtures and demos; not the env).

    Each step: ``u_des = desired_control(desired_policy, x, DesiredContext.from_states(x, desired_speed))``,
    ``u = responsibility_filter(u_des, x, gamma, present_t, radii).u``, ``x <- dynamics.step(x, u, dt)``. Agents
    absent at a step get ``u = 0`` from the filter and coast. ``initial_states (N, 4)``, ``gamma, radii (N,)``,
    ``present (n_steps, N)`` (all present if ``None``) -> ``states (n_steps, N, 4)`` (step t's state) and
    ``controls (n_steps, N, 2)`` (the control applied at step t).
    """
    import jax

    n_agents = initial_states.shape[0]
    present = np.ones((n_steps, n_agents), bool) if present is None else np.asarray(present, bool)
    step_fn = _filtered_step(desired_policy, float(desired_speed), float(dt))
    x = np.asarray(initial_states)
    states, controls = [], []
    for t in range(n_steps):
        u, nxt = step_fn(x, np.asarray(gamma), np.asarray(radii), present[t])
        states.append(np.asarray(x))
        controls.append(np.asarray(u))
        x = nxt
    jax.block_until_ready(x)
    return np.stack(states), np.stack(controls)


_STEP_CACHE: dict = {}


def _filtered_step(desired_policy: str, desired_speed: float, dt: float):
    """One jitted closed-loop step per (policy, speed, dt), so repeated fixtures compile once."""
    key = (desired_policy, desired_speed, dt)
    if key not in _STEP_CACHE:
        import jax

        from resp_env.desired import DesiredContext, desired_control
        from resp_env.dynamics import step
        from resp_env.filter import responsibility_filter

        def one_step(x, gamma, radii, present_t):
            u_des = desired_control(desired_policy, x, DesiredContext.from_states(x, desired_speed))
            u = responsibility_filter(u_des, x, gamma, present_t, radii).u
            return u, step(x, u, dt)

        _STEP_CACHE[key] = jax.jit(one_step)
    return _STEP_CACHE[key]
