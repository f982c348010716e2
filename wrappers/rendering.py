"""Rendering of the host faces (PettingZoo and Gymnasium envs): ``rgb_array`` frames and the ``human`` window."""

from __future__ import annotations

import gymnasium
import numpy as np

from resp_env.env_types import EnvState
from resp_env.render import SceneRenderer
from scenarios.base import Scenario

RENDER_MODES = ["rgb_array", "human"]
_NON_INTERACTIVE_BACKENDS = ("agg", "pdf", "ps", "svg", "cairo", "template")


def check_render_mode(render_mode: str | None) -> str | None:
    if render_mode is not None and render_mode not in RENDER_MODES:
        raise ValueError(f"unknown render_mode {render_mode!r}; choose one of {RENDER_MODES}")
    return render_mode


class HostRenderer:
    """Draws the core state of one environment (discs coloured by gamma on a log scale, ``resp_env.render``) and,
    in ``human`` mode, shows the frame in a matplotlib window (or warns once where no window can open)."""

    def __init__(self, scenario: Scenario, gamma_range: tuple[float, float], render_fps: int, offset: float, dt: float):
        self.scenario = scenario
        self.dt = dt
        self.gamma_range = gamma_range
        self.offset = offset
        self.render_fps = render_fps
        self._renderer: SceneRenderer | None = None
        self._figure = None
        self._image = None
        self._warned_headless = False

    def frame(self, state: EnvState, gamma: np.ndarray, title: str, ego: int | None = None) -> np.ndarray:
        """``(H, W, 3)`` uint8 frame of ``state`` with each slot's disc coloured by ``gamma (N,)``, slot ``ego``
        marked."""
        if self._renderer is None:
            self._renderer = SceneRenderer(self.scenario.extent, gamma_range=self.gamma_range, offset=self.offset)
        self._renderer.draw(state.states, state.present, state.radii, gamma, np.asarray(state.route), title=title,
                            ego=ego)
        return self._renderer.rgb()

    def render(self, render_mode: str | None, state: EnvState | None, gamma_of, ego_id: int | None = None):
        """What ``Env.render()`` returns: the frame (``"rgb_array"``), or ``None`` after showing it (``"human"``) or
        warning that no ``render_mode`` was chosen. ``gamma_of(state)`` gives the gammas to colour by; the agent
        with id ``ego_id`` is marked while it is in the scene. The title is the episode time in seconds."""
        if render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if state is None:
            raise RuntimeError("call reset() before render()")
        ego = None
        if ego_id is not None:
            slots = np.nonzero(np.asarray(state.present) & (np.asarray(state.agent_id) == ego_id))[0]
            ego = int(slots[0]) if slots.size else None
        frame = self.frame(state, gamma_of(state), title=f"t = {int(state.time) * self.dt:.1f} s", ego=ego)
        if render_mode == "rgb_array":
            return frame
        self.show(frame)
        return None

    def show(self, frame: np.ndarray) -> None:
        """Display in a window when an interactive matplotlib backend is available; else warn once and draw only."""
        import matplotlib

        backend = matplotlib.get_backend().lower()
        if backend in _NON_INTERACTIVE_BACKENDS or "inline" in backend:
            if not self._warned_headless:
                gymnasium.logger.warn(
                    f"render_mode='human' cannot open a window: matplotlib backend {backend!r} is non-interactive "
                    "(no display?); frames are drawn but not shown. Use render_mode='rgb_array' to get them."
                )
                self._warned_headless = True
            return
        import matplotlib.pyplot as plt

        if self._figure is None:
            self._figure = plt.figure("resp")
            self._image = self._figure.add_subplot(111).imshow(frame)
            self._figure.axes[0].set_axis_off()
        else:
            self._image.set_data(frame)
        plt.pause(1.0 / self.render_fps)

    def close(self) -> None:
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = None
        self._renderer = None
