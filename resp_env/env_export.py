"""Export rollouts as GIFs (agents coloured by the gamma they acted with), written atomically.

INTERACTION-style track files of a rollout are written by ``training.data.export.export_trajectory`` (the
project's one track writer; the env core does not depend on the data pipeline).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from resp_env.render import SceneRenderer, extent_of, write_gif
from resp_env.rollout import Trajectory


def export_gif(
    trajectory: Trajectory,
    path: str | os.PathLike,
    env_index: int = 0,
    fps: int = 10,
    extent: tuple[float, float, float, float] | None = None,
    gamma_range: tuple[float, float] = (0.0, 1.0),
) -> Path:
    """Animate environment ``env_index`` (agents coloured by the gamma they acted with) as a GIF."""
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
    return write_gif(path, frames, 1.0 / fps)
