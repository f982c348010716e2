"""Figures of a counterfactual replay: side-by-side paths (PNG) and a side-by-side animation (GIF)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from resp_env.rollout import Trajectory
from training.counterfactual.replay_scene import ReplayScene
from training.run_folder import save_figure
from training.run_folder import new_figure
from resp_env.render import SceneRenderer, write_gif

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
    """Paths of every agent in both replays (altered agents in red, recorded future dashed where known) and every
    agent's gamma over time on a log scale (factual solid, counterfactual dashed), agents named in its legend."""
    import textwrap

    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    present = np.asarray(replay.scene.present, bool)
    extent = _extent(replay, factual, counterfactual)
    fig, axes = new_figure(1, 3, figsize=(16, 5.5), gridspec_kw={"width_ratios": [1, 1, 0.9]})
    colour = {i: "crimson" if altered[i] else OTHER_COLOURS[i % len(OTHER_COLOURS)] for i in np.flatnonzero(present)}
    for ax, traj, name in zip(axes[:2], (factual, counterfactual), ("factual", "counterfactual")):
        path_xy = np.concatenate([np.asarray(traj.states)[:1, :, :2], np.asarray(traj.final_states)[..., :2]])
        for i in np.flatnonzero(present):
            ax.plot(path_xy[:, i, 0], path_xy[:, i, 1], color=colour[i], lw=2.5 if altered[i] else 1.5)
            ax.add_patch(Circle(tuple(path_xy[-1, i]), float(replay.scene.radii[i]), color=colour[i], alpha=0.35))
            ax.plot(*path_xy[0, i], "o", color=colour[i], ms=4)
            ax.annotate(replay.labels[i], tuple(path_xy[0, i]), fontsize=8)
            if replay.future is not None:
                keep = replay.future_mask[: path_xy.shape[0] - 1, i]
                ax.plot(replay.future[: len(keep), i, 0][keep], replay.future[: len(keep), i, 1][keep], ls="--",
                        color="0.5", lw=0.8)
        ax.set_title(name, fontsize=10)
        ax.set_xlim(extent[0], extent[1])
        ax.set_ylim(extent[2], extent[3])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
    axes[0].set_ylabel("y (m)")
    handles = [Line2D([], [], color="crimson", lw=2.5, label="changed agent"),
               Line2D([], [], color=OTHER_COLOURS[0], lw=1.5, label="other agents"),
               Line2D([], [], color="0.4", marker="o", ls="", ms=4, label="start"),
               Line2D([], [], color="0.4", marker="o", ls="", ms=12, alpha=0.35, label="end (disc radius)")]
    if replay.future is not None:
        handles.append(Line2D([], [], color="0.5", ls="--", lw=0.8, label="recorded future"))
    axes[1].legend(handles=handles, fontsize=8, loc="best")
    ax = axes[2]
    t = (np.arange(factual.u_safe.shape[0]) + 1) * replay.dt
    for i in np.flatnonzero(present):
        g_f, g_c = np.asarray(factual.gamma)[:, i], np.asarray(counterfactual.gamma)[:, i]
        ax.plot(t, np.maximum(g_f, 1e-4), color=colour[i], lw=1.2, label=f"{replay.labels[i]} (mean {np.mean(g_f):.3g}"
                f" -> {np.mean(g_c):.3g})")
        ax.plot(t, np.maximum(g_c, 1e-4), color=colour[i], lw=1.6, ls="--")
    ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("gamma (log; floored at 1e-4 for the scale)")
    ax.set_title("gamma: factual (solid), counterfactual (dashed)", fontsize=10)
    ax.legend(fontsize=7, loc="best", title="agent (mean gamma)", title_fontsize=7)
    fig.suptitle("\n".join(textwrap.wrap(title, 140)), fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def plot_counterfactual_eval(path: Path, report: dict) -> None:
    """``resp eval counterfactual``'s figure: the passing-order flip share per change (95% bootstrap interval)
    and the distributions of the yielder's and the passer's delay at the conflict point per change."""
    changes = list(report["changes"])
    fig, axes = new_figure(1, 2, figsize=(13, 4.8))
    share = [report["changes"][c]["order_flip"] for c in changes]
    mid = np.array([s["share"] if s["share"] is not None else np.nan for s in share])
    lo = np.array([s["ci_low"] if s["ci_low"] is not None else np.nan for s in share])
    hi = np.array([s["ci_high"] if s["ci_high"] is not None else np.nan for s in share])
    x = np.arange(len(changes))
    axes[0].bar(x, np.nan_to_num(mid), color="C0", alpha=0.8)
    axes[0].errorbar(x, mid, yerr=[np.nan_to_num(mid - lo), np.nan_to_num(hi - mid)], fmt="none", ecolor="k", capsize=4)
    for xi, s in zip(x, share):
        axes[0].annotate(f"n={s['n']}", (xi, 0.02), ha="center", fontsize=8)
    axes[0].set_xticks(x, [c.replace("_", "\n") for c in changes], fontsize=8)
    axes[0].set_ylim(0, 1)
    axes[0].set_ylabel("share of conflicts whose passing order flips")
    axes[0].set_title("order flips (95% bootstrap interval)", fontsize=10)
    data, positions, colours = [], [], []
    for k, c in enumerate(changes):
        for offset, who, col in ((-0.18, "yielder", "C1"), (0.18, "passer", "C2")):
            values = [v for v in report["changes"][c]["delay_s"][who]["values"] if v is not None]
            data.append(values if values else [np.nan])
            positions.append(k + offset)
            colours.append(col)
    parts = axes[1].boxplot(data, positions=positions, widths=0.3, patch_artist=True, showfliers=True,
                            flierprops={"markersize": 3})
    for patch, col in zip(parts["boxes"], colours):
        patch.set_facecolor(col)
        patch.set_alpha(0.6)
    axes[1].axhline(0.0, color="0.5", lw=0.8)
    axes[1].set_xticks(x, [c.replace("_", "\n") for c in changes], fontsize=8)
    axes[1].set_ylabel("delay at the conflict point (s, + later)")
    axes[1].set_title("arrival-time change: yielder (orange), passer (green)", fontsize=10)
    fig.suptitle(f"{report['config']['data_name']}: {report['n_conflicts']['replayed']} conflicts, "
                 f"objective {report['config']['objective']['name']}, model {report['config']['run_name']}", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=100)


def animate_side_by_side(path: Path, replay: ReplayScene, factual: Trajectory, counterfactual: Trajectory,
                         size_px: int = 320, max_frames: int = 60) -> None:
    """A GIF: factual (left) and counterfactual (right) frame by frame, discs coloured by gamma."""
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


