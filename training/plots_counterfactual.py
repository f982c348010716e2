"""Figures of a counterfactual replay: side-by-side paths (PNG) and a side-by-side animation (GIF)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from resp_env.rollout import Trajectory
from training.replay_scene import ReplayScene
from training.run_folder import save_figure

OTHER_COLOURS = ("C0", "C1", "C2", "C4", "C5", "C6", "C7", "C8", "C9")  # no red: red marks altered agents


# -----------------------------------------------------------------------------------------------------
def _extent(replay: ReplayScene, *trajs: Trajectory, pad: float = 3.0) -> tuple[float, float, float, float]:
    present = np.asarray(replay.scene.present, bool)
    pts = np.concatenate([np.asarray(t.final_states)[:, present, :2].reshape(-1, 2) for t in trajs]
                         + [np.asarray(replay.scene.states)[present, :2]])
    centre = 0.5 * (pts.min(0) + pts.max(0))
    half = 0.5 * float(np.max(pts.max(0) - pts.min(0))) + pad
    return (centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half)


def plot_side_by_side(path: Path, replay: ReplayScene, factual: Trajectory, counterfactual: Trajectory,
                      altered: np.ndarray, title: str) -> None:
    """Paths of every agent in both replays (altered agents in red), recorded future dashed where known."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    from training.run_folder import new_figure

    present = np.asarray(replay.scene.present, bool)
    extent = _extent(replay, factual, counterfactual)
    fig, axes = new_figure(1, 2, figsize=(11, 5.5), sharex=True, sharey=True)
    for ax, traj, name in zip(axes, (factual, counterfactual), ("factual", "counterfactual")):
        path_xy = np.concatenate([np.asarray(traj.states)[:1, :, :2], np.asarray(traj.final_states)[..., :2]])
        for i in np.flatnonzero(present):
            colour = "crimson" if altered[i] else OTHER_COLOURS[i % len(OTHER_COLOURS)]
            ax.plot(path_xy[:, i, 0], path_xy[:, i, 1], color=colour, lw=2.5 if altered[i] else 1.5)
            ax.add_patch(Circle(tuple(path_xy[-1, i]), float(replay.scene.radii[i]), color=colour, alpha=0.35))
            ax.plot(*path_xy[0, i], "o", color=colour, ms=4)
            ax.annotate(replay.labels[i], tuple(path_xy[0, i]), fontsize=8)
            if replay.future is not None:
                keep = replay.future_mask[: path_xy.shape[0] - 1, i]
                ax.plot(replay.future[: len(keep), i, 0][keep], replay.future[: len(keep), i, 1][keep], ls="--",
                        color="0.5", lw=0.8)
        gamma_txt = ", ".join(f"{replay.labels[i]}:{np.nanmean(np.asarray(traj.gamma)[:, i]):.2f}" for i in np.flatnonzero(present))
        ax.set_title(f"{name}\nmean gamma {gamma_txt}", fontsize=9)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    handles = [Line2D([], [], color="crimson", lw=2.5, label="altered agent"),
               Line2D([], [], color=OTHER_COLOURS[0], lw=1.5, label="other agents"),
               Line2D([], [], color="0.4", marker="o", ls="", ms=4, label="start"),
               Line2D([], [], color="0.4", marker="o", ls="", ms=12, alpha=0.35, label="end (disc radius)")]
    if replay.future is not None:
        handles.append(Line2D([], [], color="0.5", ls="--", lw=0.8, label="recorded future"))
    axes[1].legend(handles=handles, fontsize=8, loc="best")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def animate_side_by_side(path: Path, replay: ReplayScene, factual: Trajectory, counterfactual: Trajectory,
                         size_px: int = 320, max_frames: int = 60) -> None:
    """A GIF: factual (left) and counterfactual (right) frame by frame, discs coloured by gamma."""
    from resp_env.render import SceneRenderer, write_gif

    extent = _extent(replay, factual, counterfactual)
    gamma_hi = float(max(1.0, np.nanmax(np.asarray(factual.gamma)), np.nanmax(np.asarray(counterfactual.gamma))))
    renderers = [SceneRenderer(extent, size_px, gamma_range=(0.0, gamma_hi)) for _ in range(2)]
    n_steps = factual.u_safe.shape[0]
    stride = max(1, int(np.ceil(n_steps / max_frames)))
    frames = []
    for t in range(0, n_steps, stride):
        images = []
        for renderer, traj, name in zip(renderers, (factual, counterfactual), ("factual", "counterfactual")):
            renderer.draw(np.asarray(traj.final_states)[t], np.asarray(traj.acted)[t], np.asarray(traj.radii)[t],
                          np.asarray(traj.gamma)[t], np.asarray(traj.route)[t], title=f"{name}  t={(t + 1) * replay.dt:.1f}s")
            images.append(renderer.rgb())
        frames.append(np.concatenate(images, axis=1))
    write_gif(path, frames, replay.dt * stride)


