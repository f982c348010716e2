"""Fig. 4-style figure: density of predicted gamma over time for chosen agents, with the scene drawn beside it.

For one test scene, K autoregressive rollouts (``training.transformer.rollout``) give K gammas per agent per step; each
agent's panel is a 2-D histogram (time on x, gamma on y, colour = density over the K samples). The scene panel
shows the history, the ground-truth future (dashed) and the K predicted trajectories (thin), in the ego frame,
one colour per agent.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Circle

from resp_env.dynamics import DEFAULT_DT
from resp_env.sample import SceneSample
from training.run_folder import new_figure, save_figure
from training.data.loading import load_split, with_desired
from training.transformer.evaluate import rollout_config
from training.transformer.rollout import model_policy, rollout_batch
from training.transformer.train import load_transformer

COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive")


def interacting_agents(positions: np.ndarray, present: np.ndarray, radii: np.ndarray, count: int = 3) -> list[int]:
    """The ``count`` present agents that come closest to another present agent (gap between discs, over all
    samples and steps of ``positions (K, H, N, 2)``): where constraints bind, gamma matters (Fig. 4's choice)."""
    idx = np.flatnonzero(present)
    if idx.size <= 1:
        return [int(i) for i in idx]
    pos = positions[:, :, idx]
    dist = np.linalg.norm(pos[:, :, :, None] - pos[:, :, None, :], axis=-1)
    gap = dist - (radii[idx][:, None] + radii[idx][None, :])
    gap = np.where(np.eye(idx.size, dtype=bool), np.inf, gap).min(axis=(0, 1, 3))
    return [int(i) for i in idx[np.argsort(gap, kind="stable")[:count]]]


def plot_gamma_density(
    sample: SceneSample, positions: np.ndarray, gammas: np.ndarray, path: str | Path, agents: list[int] | None = None,
    dt: float = DEFAULT_DT, title: str = "", bins: int = 24,
) -> Path:
    """``sample``: one scene (NumPy, no batch axis); ``positions (K, H, N, 2)``, ``gammas (K, H, N)``.

    ``agents``: slots to draw densities for (default: the three most interacting, ``interacting_agents``).
    Each density column is the histogram of the K gammas at that step (fraction of samples per bin); the white
    line is the sample mean.
    """
    present = np.asarray(sample.present)
    radii = np.asarray(sample.radii)
    agents = interacting_agents(positions, present, radii) if agents is None else list(agents)
    fig, axes = new_figure(1, 1 + len(agents), figsize=(4.4 * (1 + len(agents)), 4.0), squeeze=False,
                             layout="constrained")
    axes = axes[0]
    ax = axes[0]
    hist, mask = np.asarray(sample.history), np.asarray(sample.history_mask)
    states, future, future_mask = np.asarray(sample.states), np.asarray(sample.future), np.asarray(sample.future_mask)
    for i in np.flatnonzero(present):
        c = COLOURS[i % len(COLOURS)]
        for k in range(positions.shape[0]):
            ax.plot(positions[k, :, i, 0], positions[k, :, i, 1], color=c, lw=0.5, alpha=0.25, zorder=1)
        ax.plot(hist[mask[:, i], i, 1], hist[mask[:, i], i, 2], color=c, lw=2.5, zorder=2)
        ax.plot(future[future_mask[:, i], i, 0], future[future_mask[:, i], i, 1], "--", color="k", lw=1.2, zorder=3)
        ax.add_patch(Circle(states[i, :2], float(radii[i]), facecolor=c, edgecolor="k", zorder=4))
        ax.annotate(str(i), states[i, :2], xytext=(4, 4), textcoords="offset points", fontsize=9,
                    weight="bold" if i in agents else "normal", zorder=5)
    handles = [Line2D([], [], color="grey", lw=2.5, label="history"),
               Line2D([], [], color="k", ls="--", lw=1.2, label="ground truth"),
               Line2D([], [], color="grey", lw=0.5, label=f"{positions.shape[0]} rollouts")]
    ax.legend(handles=handles, loc="best", fontsize=8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, ego frame)")
    ax.set_ylabel("y (m)")
    ax.set_title("scene at T")
    chosen = gammas[..., agents]
    lo, hi = float(np.min(chosen)), float(np.max(chosen))
    pad = max(1e-3, 0.05 * (hi - lo))
    edges = np.linspace(lo - pad, hi + pad, bins + 1)
    n_steps = gammas.shape[1]
    densities = [np.stack([np.histogram(gammas[:, t, i], bins=edges)[0] for t in range(n_steps)], axis=1)
                 / max(1, gammas.shape[0]) for i in agents]
    top = max([float(d.max()) for d in densities], default=1.0)
    image = None
    for ax, i, h in zip(axes[1:], agents, densities):
        image = ax.imshow(h, origin="lower", aspect="auto", cmap="viridis", vmin=0, vmax=top,
                          extent=(0.5 * dt, dt * (n_steps + 0.5), edges[0], edges[-1]), interpolation="nearest")
        ax.plot(dt * np.arange(1, n_steps + 1), gammas[:, :, i].mean(0), color="w", lw=1.2)
        ax.set_xlabel("time after T (s)")
        ax.set_ylabel("gamma")
        ax.set_title(f"p(gamma | s), agent {i}", color=COLOURS[i % len(COLOURS)])
    if image is not None:
        fig.colorbar(image, ax=list(axes[1:]), fraction=0.02, pad=0.01, label="fraction of samples")
    fig.suptitle(title)
    return save_figure(fig, path)


def plot_first_run(run: str | Path, cache: str | Path, out: str | Path, seed: int = 0, n_samples: int = 64,
                   scene: int = 0, horizon: int = 30) -> Path:
    """Roll out the model of ``run`` on test scene ``scene`` of ``cache`` and draw ``out/gamma_density.png``."""
    model = load_transformer(run)
    samples, settings = load_split(cache, "test", None, 0, seed)
    one = with_desired(jax.tree_util.tree_map(lambda x: x[scene : scene + 1], samples), model.desired)
    pos, gam = rollout_batch(model_policy(model), one, jax.random.PRNGKey(seed), horizon, n_samples,
                             rollout_config(settings, model.desired))
    single = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), one)
    title = f"{Path(run).name}: activation {model.config.activation}, u_des {model.config.desired}"
    return plot_gamma_density(single, pos[0], gam[0], Path(out) / "gamma_density.png", title=title)
