"""Top-down drawing of a scene (matplotlib, Agg canvas: headless-safe).

Agents are discs of their CBF radius coloured by gamma on a log scale (viridis over ``log(gamma + offset)``,
``offset`` = the filter's ``beta1``, so the colour follows the agent's filter weight ``gamma + beta1`` and gammas
0.5 and 1 differ as much as 5 and 10), with velocity arrows and their remaining route drawn faintly.
``render_rgb`` returns an ``(H, W, 3)`` uint8 image; ``write_gif`` is the one GIF writer (atomic). Every frame
carries its legend: a colorbar of gamma at the right, arrow = velocity.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PatchCollection
from matplotlib.colorbar import ColorbarBase
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.patches import Circle

GAMMA_OFFSET = 0.1  # the filter's default beta1: gamma + beta1 is the agent's weight (resp_env.filter)


class SceneRenderer:
    """Reusable figure for drawing frames; ``extent = (xmin, xmax, ymin, ymax)`` in m."""

    def __init__(self, extent: tuple[float, float, float, float], size_px: int = 480, gamma_range=(0.0, 1.0),
                 offset: float = GAMMA_OFFSET):
        self.extent = extent
        self.gamma_range = gamma_range
        self.offset = offset
        lo, hi = gamma_range
        self.norm = LogNorm(vmin=max(lo + offset, 1e-6), vmax=max(hi + offset, lo + offset + 1e-6))
        dpi = 80
        self.figure = Figure(figsize=(size_px / dpi, size_px / dpi), dpi=dpi)
        self.canvas = FigureCanvasAgg(self.figure)
        self.axes = self.figure.add_axes([0.0, 0.0, 0.86, 1.0])
        self._colorbar(self.figure.add_axes([0.89, 0.08, 0.03, 0.84]))

    def _colorbar(self, cax) -> None:
        """The gamma colorbar: viridis on the log weight, ticks labelled with gamma."""
        from matplotlib import colormaps

        bar = ColorbarBase(cax, cmap=colormaps["viridis"], norm=self.norm, orientation="vertical")
        lo, hi = self.gamma_range
        ticks = [g for g in (lo, 0.0, 0.1, 1.0, 10.0, 100.0, 1e3, 1e4) if lo <= g <= hi]
        bar.set_ticks([g + self.offset for g in ticks])
        bar.set_ticklabels([f"{g:g}" for g in ticks])
        bar.ax.tick_params(labelsize=7)
        bar.set_label("gamma (log scale)", fontsize=7)

    def draw(self, states, present, radii, gamma, route=None, title: str | None = None) -> None:
        """Draw one frame: ``states (N, 4)``, ``present (N,)``, ``radii (N,)``, ``gamma (N,)``, ``route (N, W, 2)``."""
        states, present = np.asarray(states), np.asarray(present, bool)
        radii, gamma = np.asarray(radii), np.asarray(gamma)
        ax = self.axes
        ax.clear()
        xmin, xmax, ymin, ymax = self.extent
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
        ax.set_aspect("equal")
        ax.set_facecolor("#f4f4f4")
        ax.set_xticks([])
        ax.set_yticks([])
        idx = np.nonzero(present)[0]
        if route is not None:
            for i in idx:
                ax.plot(route[i, :, 0], route[i, :, 1], color="0.75", lw=1.0, zorder=1)
        if idx.size:
            colours = _viridis(self.colour_value(gamma[idx]))
            discs = [Circle((states[i, 0], states[i, 1]), radii[i]) for i in idx]
            ax.add_collection(PatchCollection(discs, facecolors=colours, edgecolors="k", linewidths=0.8, zorder=2))
            ax.quiver(
                states[idx, 0], states[idx, 1], states[idx, 2], states[idx, 3],
                angles="xy", scale_units="xy", scale=1.0, width=0.004, color="crimson", zorder=3,
            )
        if title:
            ax.text(0.02, 0.97, title, transform=ax.transAxes, va="top", fontsize=9)
        ax.text(0.02, 0.02, "disc colour: gamma (log scale, colorbar);  red arrow: velocity (1 s)",
                transform=ax.transAxes, va="bottom", fontsize=7, color="0.25")

    def colour_value(self, gamma: np.ndarray) -> np.ndarray:
        """Position in ``[0, 1]`` on the colour map of each gamma: ``log(gamma + offset)`` over the range."""
        lo, hi = self.gamma_range
        return np.asarray(self.norm(np.clip(np.asarray(gamma, np.float64), lo, hi) + self.offset))

    def rgb(self) -> np.ndarray:
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()


def _viridis(values: np.ndarray) -> np.ndarray:
    from matplotlib import colormaps

    return colormaps["viridis"](np.clip(values, 0.0, 1.0))


def render_rgb(states, present, radii, gamma, extent, route=None, title=None, size_px: int = 480,
               gamma_range=(0.0, 1.0)) -> np.ndarray:
    """One-off frame as an ``(size_px, size_px, 3)`` uint8 array."""
    renderer = SceneRenderer(extent, size_px, gamma_range)
    renderer.draw(states, present, radii, gamma, route, title)
    return renderer.rgb()


def write_gif(path: str | os.PathLike, frames: Sequence[np.ndarray], frame_s: float) -> Path:
    """Write ``frames`` (``(H, W, 3)`` uint8 each) as a looping GIF showing each for ``frame_s`` seconds."""
    import imageio.v2 as imageio

    from resp_env.atomic import atomic_path

    path = Path(path)
    with atomic_path(path, suffix=".gif") as tmp:
        imageio.mimsave(tmp, list(frames), duration=frame_s * 1000, loop=0)
    return path


def extent_of(route: np.ndarray, present: np.ndarray, pad: float = 2.0) -> tuple[float, float, float, float]:
    """A square window around the routes of present agents (fallback when a scenario gives no extent)."""
    pts = np.asarray(route)[np.asarray(present, bool)].reshape(-1, 2)
    if pts.size == 0:
        return (-10.0, 10.0, -10.0, 10.0)
    centre = 0.5 * (pts.min(0) + pts.max(0))
    half = 0.5 * float(np.max(pts.max(0) - pts.min(0))) + pad
    return (centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half)
