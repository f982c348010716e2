"""Export rollouts to the INTERACTION layout: the one writer of track files (simulated scenes, highway-env
recordings, test fixtures), so the real-data tools read them unchanged.

Writes ``ROOT/recorded_trackfiles/<scenario>/vehicle_tracks_NNN.csv`` (vehicles: ``track_id, frame_id,
timestamp_ms, [agent_type,] x, y, vx, vy, psi_rad, length, width``) and, when there are pedestrians,
``pedestrian_tracks_NNN.csv`` (``track_id, frame_id, timestamp_ms, agent_type, x, y, vx, vy``; ids prefixed with
``P``), at 10 Hz: step t of the rollout is ``frame_id = first_frame + t``, ``timestamp_ms = 100 * frame_id``.
``psi_rad`` is the given body heading or else the heading of the velocity
(``resp_env.features.heading_from_velocity``: held below 0.2 m/s). Rows are grouped by track, frames increasing,
like the dataset. Values are rounded before printing, and -0 prints as 0. Files are written atomically
(``resp_env.atomic``).

``export_trajectory`` writes an env ``resp_env.rollout.Trajectory`` (slots reused by arrivals) this way: one file
per environment, ``track_id = agent id + 1``, ``length = width = 2 r`` of the agent's disc radius r (the
scene caches' default ``half_width`` disc is then the simulated one).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from resp_env.desired import DesiredPolicy
from resp_env.atomic import atomic_open
from resp_env.dynamics import DEFAULT_DT
from resp_env.features import heading_from_velocity
from resp_env.rollout import Trajectory
from resp_env.sample import AGENT_TYPE_PEDESTRIAN
from training.data.track_schema import FRAME_MS, PEDESTRIAN_COLUMNS, TRACK_COLUMNS
from resp_env.env_types import EnvParams
from resp_env.filter import FilterParams
from resp_env.rollout import episode
from resp_env.types import Scene

VEHICLE_TYPE_NAME = "car"
PEDESTRIAN_TYPE_NAME = "pedestrian/bicycle"
# TRACK_COLUMNS (vehicles, ``include_agent_type=True``) and PEDESTRIAN_COLUMNS: training.data.track_schema.


def _write_atomic(path: Path, text: str) -> None:
    with atomic_open(path, "w", newline="") as handle:
        handle.write(text)


def _formatter(decimals: int):
    fmt = f"{{:.{decimals}f}}"
    # Rounding first and adding 0.0 turns -0.0 (and tiny negatives) into 0.0, so equal states print equally.
    return lambda values: [fmt.format(v) for v in (np.round(np.asarray(values, np.float64), decimals) + 0.0).tolist()]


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
    psi: np.ndarray | None = None,
    file_number: int = 0,
    file_digits: int = 3,
    first_frame: int = 1,
    include_agent_type: bool = True,
    decimals: int = 6,
    size_decimals: int | None = None,
) -> list[Path]:
    """Write one rollout as INTERACTION track files; returns the files written.

    ``states (T, N, 4)`` world ``[px, py, vx, vy]`` per step; ``present (T, N)``; ``track_ids (N,)`` integers or
    strings (pedestrian integer ids get a ``P`` prefix); ``lengths, widths (N,)`` (m, vehicles only);
    ``agent_types (N,)`` (0 vehicle, 1 pedestrian/bicycle); ``psi (T, N)`` the vehicles' heading (rad; default:
    the velocity heading). ``include_agent_type=False`` writes the older release's vehicle layout. The file is
    ``..._tracks_{file_number}`` zero-padded to ``file_digits``. Values are written with ``decimals`` decimals
    (the dataset uses 3), lengths and widths with ``size_decimals`` (default ``decimals``).
    """
    states = np.asarray(states, np.float64)
    present = np.asarray(present, bool)
    n_steps, n_agents, _ = states.shape
    if present.shape != (n_steps, n_agents) or len(track_ids) != n_agents:
        raise ValueError(f"present must be (T, N) = {(n_steps, n_agents)} and track_ids (N,), got "
                         f"{present.shape} and {len(track_ids)}")
    if psi is None:
        psi = heading_from_velocity(states[..., 2:], present)
    elif np.shape(psi) != (n_steps, n_agents):
        raise ValueError(f"psi must be (T, N) = {(n_steps, n_agents)}, got {np.shape(psi)}")
    agent_types = np.asarray(agent_types)
    scenario_dir = Path(root) / "recorded_trackfiles" / scenario
    value_text = _formatter(decimals)
    size_text = _formatter(decimals if size_decimals is None else size_decimals)
    vehicle_lines, pedestrian_lines = [], []
    for n in range(n_agents):
        pedestrian = agent_types[n] == AGENT_TYPE_PEDESTRIAN
        tid = track_ids[n]
        tid = f"P{tid}" if pedestrian and not str(tid).startswith("P") else str(tid)
        steps = np.flatnonzero(present[:, n])
        values = value_text(np.column_stack([states[steps, n], psi[steps, n]]).ravel())
        size = size_text([lengths[n], widths[n]])
        for i, t in enumerate(steps):
            frame = first_frame + int(t)
            fields = [tid, str(frame), str(frame * FRAME_MS)]
            if include_agent_type or pedestrian:
                fields.append(PEDESTRIAN_TYPE_NAME if pedestrian else VEHICLE_TYPE_NAME)
            fields += values[5 * i : 5 * i + 4]
            if pedestrian:
                pedestrian_lines.append(",".join(fields))
            else:
                vehicle_lines.append(",".join(fields + [values[5 * i + 4]] + size))
    written = []
    columns = TRACK_COLUMNS if include_agent_type else tuple(c for c in TRACK_COLUMNS if c != "agent_type")
    path = scenario_dir / f"vehicle_tracks_{file_number:0{file_digits}d}.csv"
    _write_atomic(path, "\n".join([",".join(columns)] + vehicle_lines) + "\n")
    written.append(path)
    if pedestrian_lines:
        path = scenario_dir / f"pedestrian_tracks_{file_number:0{file_digits}d}.csv"
        _write_atomic(path, "\n".join([",".join(PEDESTRIAN_COLUMNS)] + pedestrian_lines) + "\n")
        written.append(path)
    return written


def _frame_stride(dt: float) -> int:
    stride = FRAME_MS / 1000.0 / dt
    if abs(stride - round(stride)) > 1e-6 or round(stride) < 1:
        raise ValueError(f"track files are 10 Hz: dt={dt} must divide 0.1 s")
    return int(round(stride))


def trajectory_tracks(trajectory: Trajectory, env_index: int, dt: float,
                      heading: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Environment ``env_index`` of a trajectory simulated at ``dt``, at 10 Hz, one column per agent id (slots are
    reused by arrivals): ``export_rollout``'s ``states (T, A, 4)``, ``present (T, A)``, ``track_ids (A,)``
    (agent id + 1, increasing), ``lengths = widths = 2 r (A,)`` (the disc's bounding square, so the scene caches'
    ``half_width`` radius reads back r) and, given ``heading (T+1, B, N)`` per slot, ``psi (T, A)``."""
    stride = _frame_stride(dt)
    states = np.asarray(trajectory.states[::stride, env_index])
    present = np.asarray(trajectory.present[::stride, env_index])
    ids = np.asarray(trajectory.agent_id[::stride, env_index])
    radii = np.asarray(trajectory.radii[::stride, env_index])
    agents = np.unique(ids[present])
    frame, slot = np.nonzero(present)
    column = np.searchsorted(agents, ids[frame, slot])
    by_agent = np.zeros((states.shape[0], agents.size, 4), states.dtype)
    by_agent[frame, column] = states[frame, slot]
    seen = np.zeros((states.shape[0], agents.size), bool)
    seen[frame, column] = True
    _, first = np.unique(column, return_index=True)  # np.nonzero is frame-major: each agent's first appearance
    radius = radii[frame[first], slot[first]]
    out = {"states": by_agent, "present": seen, "track_ids": [int(a) + 1 for a in agents],
           "lengths": 2 * radius, "widths": 2 * radius}
    if heading is not None:
        per_slot = np.asarray(heading)[::stride, env_index]
        psi = np.zeros((states.shape[0], agents.size), np.float64)
        psi[frame, column] = per_slot[frame, slot]
        out["psi"] = psi
    return out


def export_trajectory(trajectory: Trajectory, root: str | os.PathLike, scene_name: str, dt: float,
                      first_file: int = 0, heading: np.ndarray | None = None) -> list[Path]:
    """Write one ``vehicle_tracks_NNN.csv`` per environment of ``trajectory`` (NNN = ``first_file`` + environment
    index) under ``root/recorded_trackfiles/scene_name`` with 3 decimals; returns the files. ``heading (T+1, B, N)``
    is the body heading written as ``psi_rad`` (default: the velocity's)."""
    if not scene_name or os.sep in scene_name:
        raise ValueError(f"scene_name must be a plain directory name, got {scene_name!r}")
    _frame_stride(dt)
    paths = []
    for b in range(trajectory.n_envs):
        tracks = trajectory_tracks(trajectory, b, dt, heading)
        paths += export_rollout(root, scene_name, agent_types=np.zeros(len(tracks["track_ids"]), int), file_number=first_file + b,
                                decimals=3, **tracks)
    return paths


ROUTE_LENGTH = 1000.0  # m: far enough that no fixture agent reaches its route's end


def filtered_rollout(
    initial_states: np.ndarray,
    gamma: np.ndarray,
    radii: np.ndarray,
    n_steps: int,
    *,
    present: np.ndarray | None = None,
    desired: DesiredPolicy | None = None,
    desired_speed: float = 8.0,
    dt: float = DEFAULT_DT,
) -> tuple[np.ndarray, np.ndarray]:
    """A small closed-loop scene for fixtures: the env's own rollout (``resp_env.rollout.episode``, the one loop)
    of agents that keep the fixed ``gamma (N,)`` and head along their initial velocity (a straight 1 km route, so
    nobody exits), with ``desired_speed``, the default filter, no arrivals and no removal after collisions.

    ``initial_states (N, 4)``, ``radii (N,)``; ``present (n_steps, N)`` only says which rows will be written (every
    agent drives in the simulation). Returns ``states (n_steps, N, 4)`` (the state at step t) and
    ``controls (n_steps, N, 2)`` (the filtered control applied at step t).
    """
    import jax

    x0 = np.asarray(initial_states, np.float32)
    n_agents = x0.shape[0]
    if present is not None and np.asarray(present).shape != (n_steps, n_agents):
        raise ValueError(f"present must have shape {(n_steps, n_agents)}; got {np.asarray(present).shape}")
    heading = np.arctan2(x0[:, 3], x0[:, 2])
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    route = np.stack([x0[:, :2], x0[:, :2] + ROUTE_LENGTH * direction], axis=1).astype(np.float32)
    scene = Scene(
        states=x0, present=np.ones(n_agents, bool), radii=np.asarray(radii, np.float32), route=route,
        desired_speed=np.full(n_agents, desired_speed, np.float32), u_des=np.zeros((n_agents, 2), np.float32),
        agent_id=np.arange(n_agents, dtype=np.int32),
    )
    params = EnvParams(
        dt=float(dt), horizon=n_steps, max_agents=n_agents, filter=FilterParams(), action_mode="responsibility",
        desired=desired or DesiredPolicy(), terminate_on_collision=False, arrivals=None,
    )
    gammas = jax.numpy.asarray(gamma, jax.numpy.float32)
    _, traj = episode(jax.random.PRNGKey(0), params, jax.tree_util.tree_map(jax.numpy.asarray, scene),
                      lambda key, obs, state, p: gammas, n_steps)
    return np.asarray(traj.states[:-1], np.float64), np.asarray(traj.u_safe, np.float64)


