"""Top-down drawing of a scene (matplotlib, Agg canvas: headless-safe).

Agents are discs of their CBF radius coloured by gamma on a log scale (viridis over ``log(gamma + offset)``,
``offset`` = the filter's ``beta1``, so the colour follows the agent's filter weight ``gamma + beta1`` and gammas
0.5 and 1 differ as much as 5 and 10), with velocity arrows and their remaining route drawn faintly; one agent may
be marked (``ego``: a ring labelled "ego", the Gymnasium env's controlled agent). ``render_rgb`` returns an
``(H, W, 3)`` uint8 image; ``write_gif`` is the one GIF writer (atomic). Every frame carries its legend: a colorbar
of gamma at the right (its label inside the frame), arrow = velocity.

Frames are ``size_px`` wide and as high as the scene's extent needs (its aspect ratio at the scene's width, between
``MIN_HEIGHT`` of the width and square), so a corridor fills its frame instead of a strip of a square one.
``SceneRenderer`` draws the static parts (background, legend, colorbar) once and caches them as pixels; a frame
restores that background and draws only the agents' artists, which it updates in place (blitting: no figure or
artist is rebuilt per frame).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colorbar import ColorbarBase
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from resp_env.atomic import atomic_path

GAMMA_OFFSET = 0.1  # the filter's default beta1: gamma + beta1 is the agent's weight (resp_env.filter)
DPI = 80
COLORBAR_PANEL = 0.2  # fraction of the width right of the scene: the bar, its tick labels and its label
MIN_HEIGHT = 0.4  # the lowest frame, as a fraction of its width (room for the colorbar's ticks)
EGO_COLOUR = "#e6007e"
TICK_GAP_PX = 11.0  # 7-pt tick labels at 80 dpi are ~8 px high
_LEGEND = "disc colour: gamma (log scale, colorbar);  red arrow: velocity (1 s)"


def frame_height(extent: tuple[float, float, float, float], size_px: int) -> int:
    """Pixel height of a frame ``size_px`` wide showing ``extent = (xmin, xmax, ymin, ymax)`` at equal aspect."""
    xmin, xmax, ymin, ymax = extent
    scene_width = size_px * (1.0 - COLORBAR_PANEL)
    return int(round(np.clip(scene_width * (ymax - ymin) / (xmax - xmin), MIN_HEIGHT * size_px, size_px)))


class SceneRenderer:
    """Reusable figure for drawing frames; ``extent = (xmin, xmax, ymin, ymax)`` in m (module docstring)."""

    def __init__(self, extent: tuple[float, float, float, float], size_px: int = 480, gamma_range=(0.0, 1.0),
                 offset: float = GAMMA_OFFSET):
        self.extent = extent
        self.gamma_range = gamma_range
        self.offset = offset
        lo, hi = gamma_range
        self.norm = LogNorm(vmin=max(lo + offset, 1e-6), vmax=max(hi + offset, lo + offset + 1e-6))
        height = frame_height(extent, size_px)
        self.figure = Figure(figsize=(size_px / DPI, height / DPI), dpi=DPI)
        self.canvas = FigureCanvasAgg(self.figure)
        self.axes = self.figure.add_axes([0.0, 0.0, 1.0 - COLORBAR_PANEL, 1.0])
        self._static_scene()
        self.colorbar = self._colorbar(self.figure.add_axes([1.0 - COLORBAR_PANEL + 0.05, 0.08, 0.03, 0.84]),
                                       bar_px=0.84 * height)
        ax = self.axes
        self._routes = LineCollection([], colors="0.75", linewidths=1.0, zorder=1, animated=True)
        ax.add_collection(self._routes)
        self._discs: list[Circle] = []
        self._quiver = None
        self._ego_ring = Circle((0.0, 0.0), 1.0, fill=False, edgecolor=EGO_COLOUR, linewidth=2.0, zorder=4,
                                visible=False, animated=True)
        ax.add_patch(self._ego_ring)
        self._ego_label = ax.text(0.0, 0.0, "ego", color=EGO_COLOUR, fontsize=8, fontweight="bold", ha="center",
                                  va="bottom", zorder=5, visible=False, animated=True)
        self._title = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=9, animated=True)
        self._background = None

    def _static_scene(self) -> None:
        ax = self.axes
        xmin, xmax, ymin, ymax = self.extent
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
        ax.set_aspect("equal", adjustable="datalim")  # a frame clipped to MIN_HEIGHT shows more world, not blank
        ax.set_facecolor("#f4f4f4")
        ax.set_xticks([])
        ax.set_yticks([])
        for spine in ax.spines.values():  # the frame's edge is the scene's; a spine would lie under the agents
            spine.set_visible(False)
        ax.text(0.02, 0.02, _LEGEND, transform=ax.transAxes, va="bottom", fontsize=7, color="0.25")

    def _colorbar(self, cax, bar_px: float) -> ColorbarBase:
        """The gamma colorbar: viridis on the log weight, ticks labelled with gamma (those closer than
        ``TICK_GAP_PX`` to the one below left out, so labels never overlap on a low frame), its label left of the
        bar."""
        bar = ColorbarBase(cax, cmap=colormaps["viridis"], norm=self.norm, orientation="vertical")
        lo, hi = self.gamma_range
        ticks = []
        for g in (lo, 0.0, 0.1, 1.0, 10.0, 100.0, 1e3, 1e4):
            if lo <= g <= hi and (not ticks or bar_px * (self.colour_value(g) - self.colour_value(ticks[-1]))
                                  >= TICK_GAP_PX):
                ticks.append(g)
        bar.set_ticks([g + self.offset for g in ticks])
        bar.set_ticklabels([f"{g:g}" for g in ticks])
        bar.ax.tick_params(labelsize=7)
        bar.set_label("gamma (log scale)", fontsize=7)
        bar.ax.yaxis.set_label_position("left")
        return bar

    def _disc_pool(self, n: int) -> list[Circle]:
        while len(self._discs) < n:
            disc = Circle((0.0, 0.0), 1.0, edgecolor="k", linewidth=0.8, zorder=2, visible=False, animated=True)
            self.axes.add_patch(disc)
            self._discs.append(disc)
        return self._discs

    def _arrows(self, n: int):
        if self._quiver is None or self._quiver.N != n:
            if self._quiver is not None:
                self._quiver.remove()
            zeros = np.zeros(n)
            self._quiver = self.axes.quiver(zeros, zeros, zeros, zeros, angles="xy", scale_units="xy", scale=1.0,
                                            width=0.004, color="crimson", zorder=3, minlength=0.0, animated=True)
        return self._quiver

    def draw(self, states, present, radii, gamma, route=None, title: str | None = None, ego: int | None = None) -> None:
        """Set one frame: ``states (N, 4)``, ``present (N,)``, ``radii (N,)``, ``gamma (N,)``, ``route (N, W, 2)``;
        ``ego``: the slot to mark (drawn only while present). ``rgb`` renders it."""
        states, present = np.asarray(states, np.float64), np.asarray(present, bool)
        radii, gamma = np.asarray(radii, np.float64), np.asarray(gamma)
        n = states.shape[0]
        idx = np.nonzero(present)[0]
        self._routes.set_segments([] if route is None else [np.asarray(route)[i] for i in idx])
        colours = _viridis(self.colour_value(gamma))
        for i, disc in enumerate(self._disc_pool(n)):
            shown = i < n and bool(present[i])
            disc.set_visible(shown)
            if shown:
                disc.set_center((states[i, 0], states[i, 1]))
                disc.set_radius(radii[i])
                disc.set_facecolor(colours[i])
        arrows = self._arrows(n)
        arrows.set_offsets(states[:, :2])
        velocity = np.where(present[:, None], states[:, 2:], 0.0)
        arrows.set_UVC(velocity[:, 0], velocity[:, 1])
        marked = ego is not None and 0 <= ego < n and bool(present[ego])
        self._ego_ring.set_visible(marked)
        self._ego_label.set_visible(marked)
        if marked:
            x, y, r = states[ego, 0], states[ego, 1], radii[ego]
            self._ego_ring.set_center((x, y))
            self._ego_ring.set_radius(1.6 * r)
            self._ego_label.set_position((x, y + 1.8 * r))
        self._title.set_text(title or "")

    def _animated(self):
        return [self._routes, *self._discs, *([self._quiver] if self._quiver is not None else []), self._ego_ring,
                self._ego_label, self._title]

    def colour_value(self, gamma: np.ndarray) -> np.ndarray:
        """Position in ``[0, 1]`` on the colour map of each gamma: ``log(gamma + offset)`` over the range."""
        lo, hi = self.gamma_range
        weight = np.clip(np.asarray(gamma, np.float64), lo, hi) + self.offset
        low, high = np.log(self.norm.vmin), np.log(self.norm.vmax)  # self.norm's map, without its masked arrays
        return (np.log(weight) - low) / (high - low)

    def rgb(self) -> np.ndarray:
        """The frame set by ``draw``, ``(H, W, 3)`` uint8: the cached background plus the agents' artists."""
        if self._background is None:
            self.canvas.draw()  # the static parts only: the agents' artists are animated
            self._background = self.canvas.copy_from_bbox(self.figure.bbox)
        self.canvas.restore_region(self._background)
        for artist in self._animated():
            if artist.get_visible():
                self.axes.draw_artist(artist)
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()


def _viridis(values: np.ndarray) -> np.ndarray:
    return colormaps["viridis"](np.clip(values, 0.0, 1.0))


def render_rgb(states, present, radii, gamma, extent, route=None, title=None, size_px: int = 480,
               gamma_range=(0.0, 1.0), ego: int | None = None) -> np.ndarray:
    """One-off frame as an ``(H, size_px, 3)`` uint8 array (``H``: ``frame_height``)."""
    renderer = SceneRenderer(extent, size_px, gamma_range)
    renderer.draw(states, present, radii, gamma, route, title, ego)
    return renderer.rgb()


def write_gif(path: str | os.PathLike, frames: Sequence[np.ndarray], frame_s: float) -> Path:
    """Write ``frames`` (``(H, W, 3)`` uint8 each) as a looping GIF showing each for ``frame_s`` seconds."""
    import imageio.v2 as imageio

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
