"""Figures of the synthetic experiment (the paper's Fig. 3), as PNGs.

(a) true density of gamma_1 against the relative x-distance, (b) the model's estimate (2-D histogram of its
samples, normalised per dx column), (c) agent 1's true vs estimated x-acceleration.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from resp_env.gamma_laws import CorridorBimodalLaw, corridor_bimodal_density
from training.synthetic.evaluate import EvalResult
from training.run_folder import new_figure, save_figure

GAMMA_RANGE = (0.0, 1.0)
N_DX, N_GAMMA = 12, 50


def _dx_edges(dx: np.ndarray) -> np.ndarray:
    return np.linspace(float(dx.min()), float(dx.max()), N_DX + 1)


def _true_density(dx_mid: np.ndarray, g_mid: np.ndarray, law: CorridorBimodalLaw) -> np.ndarray:
    return np.asarray(jax.vmap(lambda d: corridor_bimodal_density(jnp.asarray(g_mid), d, law))(jnp.asarray(dx_mid)))


def _true_density_panel(ax, dx: np.ndarray, law: CorridorBimodalLaw) -> float:
    dx_edges = _dx_edges(dx)
    gamma_edges = np.linspace(*GAMMA_RANGE, N_GAMMA + 1)
    dx_mid, g_mid = 0.5 * (dx_edges[1:] + dx_edges[:-1]), 0.5 * (gamma_edges[1:] + gamma_edges[:-1])
    dens = _true_density(dx_mid, g_mid, law)
    mesh = ax.pcolormesh(dx_edges, gamma_edges, dens.T, shading="flat", cmap="viridis", vmin=0.0, vmax=dens.max())
    ax.figure.colorbar(mesh, ax=ax, label="density")
    ax.set_title("(a) true p($\\gamma_1$ | relative x)")
    return float(dens.max())


def _estimated_density_panel(ax, dx: np.ndarray, gamma1: np.ndarray, vmax: float) -> None:
    """Per-dx-column density of the samples, on the true panel's colour scale (so (a) and (b) compare)."""
    dx_edges = _dx_edges(dx)
    gamma_edges = np.linspace(*GAMMA_RANGE, N_GAMMA + 1)
    k = gamma1.shape[1]
    hist, _, _ = np.histogram2d(np.repeat(dx, k), gamma1.reshape(-1), bins=[dx_edges, gamma_edges])
    width = gamma_edges[1] - gamma_edges[0]
    dens = hist / np.maximum(hist.sum(axis=1, keepdims=True), 1) / width
    mesh = ax.pcolormesh(dx_edges, gamma_edges, dens.T, shading="flat", cmap="viridis", vmin=0.0, vmax=vmax)
    ax.figure.colorbar(mesh, ax=ax, label="density (scale of (a))")
    ax.set_title("(b) estimated p($\\gamma_1$ | relative x)")


def _controls_panel(ax, u_true: np.ndarray, u_model: np.ndarray) -> None:
    values = np.concatenate([u_true.ravel(), u_model.ravel()])
    edges = np.linspace(np.quantile(values, 0.002), np.quantile(values, 0.998), 80)
    ax.hist(u_true.ravel(), bins=edges, density=True, alpha=0.55, color="tab:blue", label="ground truth")
    ax.hist(u_model.ravel(), bins=edges, density=True, alpha=0.55, color="tab:orange", label="sampled $\\gamma$")
    ax.set_xlabel("$u_{x,1}$ (m/s$^2$)")
    ax.set_ylabel("density")
    ax.set_title("(c) agent 1's x-acceleration")
    ax.legend(fontsize=8)


def _label(ax) -> None:
    ax.set_xlabel("relative x-distance |$p_{x,1} - p_{x,2}$| (m)")
    ax.set_ylabel("$\\gamma_1$")


def write_figures(result: EvalResult, out_dir: str | Path, law: CorridorBimodalLaw = CorridorBimodalLaw()) -> dict[str, str]:
    """Write ``fig3a_true_gamma.png``, ``fig3b_estimated_gamma.png``, ``fig3c_u_x1.png`` and the combined
    ``fig3.png`` into ``out_dir``; returns ``{name: file name}``."""
    out_dir = Path(out_dir)
    gamma1 = result.gamma_model[..., 0]
    u_true, u_model = result.u_true[..., 0, 0], result.u_model[..., 0, 0]
    files = {}
    _, scratch = new_figure()
    vmax = _true_density_panel(scratch, result.dx, law)
    for name, draw in (
        ("fig3a_true_gamma", lambda ax: (_true_density_panel(ax, result.dx, law), _label(ax))),
        ("fig3b_estimated_gamma", lambda ax: (_estimated_density_panel(ax, result.dx, gamma1, vmax), _label(ax))),
        ("fig3c_u_x1", lambda ax: _controls_panel(ax, u_true, u_model)),
    ):
        fig, ax = new_figure(figsize=(5.6, 3.6))
        draw(ax)
        fig.tight_layout()
        save_figure(fig, out_dir / f"{name}.png")
        files[name] = f"{name}.png"
    fig, axes = new_figure(1, 3, figsize=(16, 4))
    _true_density_panel(axes[0], result.dx, law)
    _label(axes[0])
    _estimated_density_panel(axes[1], result.dx, gamma1, vmax)
    _label(axes[1])
    _controls_panel(axes[2], u_true, u_model)
    fig.tight_layout()
    save_figure(fig, out_dir / "fig3.png")
    files["fig3"] = "fig3.png"
    return files
