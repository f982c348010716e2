"""Export rollouts: INTERACTION-style track files (so the real-data pipeline reads simulated scenes) and GIFs.

Track files follow the official layout ``<root>/recorded_trackfiles/<scene>/vehicle_tracks_NNN.csv`` at 10 Hz with
columns ``track_id, frame_id, timestamp_ms, agent_type, x, y, vx, vy, psi_rad, length, width``: one file per
environment of the batch, ``track_id = agent id + 1`` and ``frame_id = step + 1`` (the dataset counts from 1),
rows sorted by track then frame. ``psi_rad`` is the velocity heading (held while an agent is at rest);
``length = 2 r`` and ``width = r`` of the agent's disc radius r. Writes are atomic (temporary file, ``os.replace``).
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

from resp_env.render import SceneRenderer, extent_of
from resp_env.rollout import Trajectory

TRACK_COLUMNS = ("track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx", "vy", "psi_rad", "length", "width")
TRACK_DT = 0.1


def _frame_stride(dt: float) -> int:
    stride = TRACK_DT / dt
    if abs(stride - round(stride)) > 1e-6 or round(stride) < 1:
        raise ValueError(f"track files are 10 Hz: dt={dt} must divide 0.1 s")
    return int(round(stride))


def track_rows(trajectory: Trajectory, env_index: int, dt: float) -> list[tuple]:
    """Rows (``TRACK_COLUMNS`` order) of environment ``env_index`` of a trajectory simulated at ``dt``."""
    stride = _frame_stride(dt)
    states = np.asarray(trajectory.states[::stride, env_index])
    present = np.asarray(trajectory.present[::stride, env_index])
    ids = np.asarray(trajectory.agent_id[::stride, env_index])
    radii = np.asarray(trajectory.radii[::stride, env_index])
    rows = []
    heading: dict[int, float] = {}
    for frame in range(states.shape[0]):
        for slot in np.nonzero(present[frame])[0]:
            x, y, vx, vy = (float(v) for v in states[frame, slot])
            track = int(ids[frame, slot]) + 1
            if np.hypot(vx, vy) > 1e-3 or track not in heading:
                heading[track] = float(np.arctan2(vy, vx))
            r = float(radii[frame, slot])
            rows.append((track, frame + 1, (frame + 1) * 100, "car", x, y, vx, vy, heading[track], 2 * r, r))
    rows.sort(key=lambda row: (row[0], row[1]))
    return rows


def _atomic_write_csv(path: Path, rows: list[tuple]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(TRACK_COLUMNS)
        for row in rows:
            writer.writerow([f"{v:.3f}" if isinstance(v, float) else v for v in row])
    os.replace(tmp, path)


def export_interaction_tracks(trajectory: Trajectory, root: str | os.PathLike, scene_name: str, dt: float) -> list[Path]:
    """Write one ``vehicle_tracks_NNN.csv`` per environment under ``root/recorded_trackfiles/scene_name``."""
    if not scene_name or os.sep in scene_name:
        raise ValueError(f"scene_name must be a plain directory name, got {scene_name!r}")
    folder = Path(root) / "recorded_trackfiles" / scene_name
    paths = []
    for b in range(trajectory.n_envs):
        path = folder / f"vehicle_tracks_{b:03d}.csv"
        _atomic_write_csv(path, track_rows(trajectory, b, dt))
        paths.append(path)
    return paths


def export_gif(
    trajectory: Trajectory,
    path: str | os.PathLike,
    env_index: int = 0,
    fps: int = 10,
    extent: tuple[float, float, float, float] | None = None,
    gamma_range: tuple[float, float] = (0.0, 1.0),
) -> Path:
    """Animate environment ``env_index`` (agents coloured by the gamma they acted with) as a GIF."""
    import imageio.v2 as imageio

    path = Path(path)
    states = np.asarray(trajectory.states[:, env_index])
    present = np.asarray(trajectory.present[:, env_index])
    radii = np.asarray(trajectory.radii[:, env_index])
    route = np.asarray(trajectory.route[:, env_index])
    gamma = np.asarray(trajectory.gamma[:, env_index])
    gamma = np.concatenate([gamma, gamma[-1:]], axis=0)
    if extent is None:
        extent = extent_of(route[0], present[0])
    renderer = SceneRenderer(extent, size_px=360, gamma_range=gamma_range)
    frames = []
    for t in range(states.shape[0]):
        renderer.draw(states[t], present[t], radii[t], gamma[t], route[t], title=f"t = {t}")
        frames.append(renderer.rgb())
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    imageio.mimsave(tmp, frames, duration=1.0 / fps, loop=0)
    os.replace(tmp, path)
    return path
