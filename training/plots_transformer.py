"""Fig. 4-style figure: density of predicted gamma over time for chosen agents, with the scene drawn beside it.

For one test scene, K autoregressive rollouts (``training.rollout``) give K gammas per agent per step; each
agent's panel is a 2-D histogram (time on x, gamma on y, colour = density over the K samples). The scene panel
shows the history, the ground-truth future (dashed) and the K predicted trajectories (thin), in the ego frame,
one colour per agent.
"""

from __future__ import annotations

from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from resp_env.sample import SceneSample  # noqa: E402
from training.run_folder import save_figure  # noqa: E402

COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown")


def plot_gamma_density(
    sample: SceneSample, positions: np.ndarray, gammas: np.ndarray, path: str | Path, agents: list[int] | None = None,
    dt: float = 0.1, title: str = "",
) -> Path:
    """``sample``: one scene (NumPy, no batch axis); ``positions (K, H, N, 2)``, ``gammas (K, H, N)``."""
    present = np.asarray(sample.present)
    agents = [int(i) for i in np.flatnonzero(present)[:3]] if agents is None else agents
    fig, axes = plt.subplots(1, 1 + len(agents), figsize=(4.2 * (1 + len(agents)), 3.8))
    ax = axes[0]
    hist, mask = np.asarray(sample.history), np.asarray(sample.history_mask)
    for i in np.flatnonzero(present):
        c = COLOURS[i % len(COLOURS)]
        ax.plot(hist[mask[:, i], i, 1], hist[mask[:, i], i, 2], color=c, lw=2)
        fut_ok = np.asarray(sample.future_mask)[:, i]
        ax.plot(np.asarray(sample.future)[fut_ok, i, 0], np.asarray(sample.future)[fut_ok, i, 1], "--", color=c, lw=1.5)
        for k in range(positions.shape[0]):
            ax.plot(positions[k, :, i, 0], positions[k, :, i, 1], color=c, lw=0.4, alpha=0.4)
        ax.add_patch(plt.Circle(np.asarray(sample.states)[i, :2], float(sample.radii[i]), color=c, alpha=0.3))
        ax.annotate(str(i), np.asarray(sample.states)[i, :2])
    ax.set_aspect("equal")
    ax.set_title("scene (ego frame): history, truth --, samples")
    lo, hi = float(np.min(gammas[..., agents])), float(np.max(gammas[..., agents]))
    bins = np.linspace(lo - 1e-3, hi + 1e-3, 40)
    for ax, i in zip(axes[1:], agents):
        h = np.stack([np.histogram(gammas[:, t, i], bins=bins)[0] for t in range(gammas.shape[1])], axis=1)
        ax.imshow(h / max(1, gammas.shape[0]), origin="lower", aspect="auto", cmap="viridis",
                  extent=(dt, dt * gammas.shape[1], bins[0], bins[-1]))
        ax.set_xlabel("time after T (s)")
        ax.set_ylabel(f"gamma of agent {i}")
        ax.set_title(f"p(gamma_{i} | s)", color=COLOURS[i % len(COLOURS)])
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_first_run(run: str | Path, cache: str | Path, out: str | Path, seed: int = 0, n_samples: int = 64,
                   scene: int = 0, horizon: int = 30) -> Path:
    """Roll out the model of ``run`` on test scene ``scene`` of ``cache`` and draw ``out/gamma_density.png``."""
    from training.eval_transformer import load_split, rollout_config
    from training.rollout import model_policy, rollout_batch
    from training.train_transformer import load_transformer

    model = load_transformer(run)
    samples, settings = load_split(cache, "test", model.config.desired, 0, seed)
    one = jax.tree_util.tree_map(lambda x: x[scene : scene + 1], samples)
    pos, gam = rollout_batch(model_policy(model), one, jax.random.PRNGKey(seed), horizon, n_samples,
                             rollout_config(settings, model.config.desired))
    single = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), one)
    title = f"{Path(run).name}: activation {model.config.activation}, u_des {model.config.desired}"
    return plot_gamma_density(single, pos[0], gam[0], Path(out) / "gamma_density.png", title=title)
