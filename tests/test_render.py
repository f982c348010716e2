"""Frames (``resp_env.render``, ``wrappers.rendering``; no JAX): sized to the scene's extent, the colorbar's label and
ticks inside the frame, the ego marked, the time in seconds, and the cached-background frames pixel for pixel the
frames of a full redraw (no artist left over from an earlier frame, none rebuilt)."""

from types import SimpleNamespace

import numpy as np
import pytest
from matplotlib.colors import to_rgb

from resp_env.env_types import GAMMA_RANGE
from resp_env.render import EGO_COLOUR, SceneRenderer, frame_height
from wrappers.rendering import HostRenderer

CORRIDOR_EXTENT = (-11.0, 11.0, -5.5, 5.5)  # scenarios.corridor's default extent
SQUARE_EXTENT = (-22.0, 22.0, -22.0, 22.0)


def scene(shift: float = 0.0, n: int = 4):
    states = np.array([[-3 + shift, 0, 1.5, 0], [4 - shift, 0.2, -1.2, 0], [0, 3, 0, -1], [1, 1, 0, 0]], float)[:n]
    present = np.array([True, True, True, False])[:n]
    radii = np.full(n, 0.5)
    gamma = np.array([0.1, 10.0, 1.0, 5.0])[:n]
    route = np.stack([np.linspace(s[:2], s[:2] + 10 * np.sign(s[2:] + 1e-9), 5) for s in states])
    return states, present, radii, gamma, route


def renderer(extent=CORRIDOR_EXTENT) -> SceneRenderer:
    return SceneRenderer(extent, 480, gamma_range=GAMMA_RANGE, offset=0.1)


def full_redraw(r: SceneRenderer) -> np.ndarray:
    """The frame drawn the slow way: every artist, nothing cached."""
    animated = [a for a in r.axes.get_children() if a.get_animated()]
    for artist in animated:
        artist.set_animated(False)
    r.canvas.draw()
    frame = np.asarray(r.canvas.buffer_rgba())[..., :3].copy()
    for artist in animated:
        artist.set_animated(True)
    return frame


def test_frames_are_sized_to_the_extent():
    assert renderer().rgb().shape == (frame_height(CORRIDOR_EXTENT, 480), 480, 3) == (192, 480, 3)
    assert renderer(SQUARE_EXTENT).rgb().shape == (384, 480, 3)  # the scene square, the colorbar right of it
    assert frame_height((-100.0, 100.0, -1.0, 1.0), 480) == 192  # a thin strip keeps room for the colorbar


@pytest.mark.parametrize("extent", [CORRIDOR_EXTENT, SQUARE_EXTENT])
def test_the_colorbar_label_and_ticks_are_inside_the_frame(extent):
    r = renderer(extent)
    r.rgb()
    canvas = r.canvas.get_renderer()
    frame = r.figure.bbox
    texts = [r.colorbar.ax.yaxis.label, *r.colorbar.ax.get_yticklabels()]
    boxes = [t.get_window_extent(canvas) for t in texts if t.get_text()]
    assert len(boxes) >= 6
    for box in boxes:
        assert frame.x0 <= box.x0 and box.x1 <= frame.x1 and frame.y0 <= box.y0 and box.y1 <= frame.y1, box
    ticks = sorted(b.y0 for b in boxes[1:])
    assert min(np.diff(ticks)) >= 8.0  # tick labels never overlap, even on the low corridor frame


def test_the_ego_is_marked_where_it_is():
    states, present, radii, gamma, route = scene()
    r = renderer()
    r.draw(states, present, radii, gamma, route, title="t = 0.0 s", ego=1)
    marked = r.rgb()
    r.draw(states, present, radii, gamma, route, title="t = 0.0 s")
    plain = r.rgb()
    ego_pixels = np.all(np.abs(marked / 255.0 - to_rgb(EGO_COLOUR)) < 0.08, axis=-1)
    assert ego_pixels.sum() > 50 and not np.all(np.abs(plain / 255.0 - to_rgb(EGO_COLOUR)) < 0.08, axis=-1).any()
    rows, cols = np.nonzero(ego_pixels)
    x, y = r.axes.transData.transform(states[1, :2])  # display pixels, origin at the bottom
    assert abs(np.median(cols) - x) < 12 and abs(np.median(r.figure.bbox.height - rows) - y) < 25
    r.draw(states, present & (np.arange(4) != 1), radii, gamma, route, ego=1)  # a departed ego is not marked
    assert not np.all(np.abs(r.rgb() / 255.0 - to_rgb(EGO_COLOUR)) < 0.08, axis=-1).any()


def test_cached_frames_are_full_redraws_and_nothing_is_rebuilt():
    r = renderer()
    figure, artists = r.figure, None
    for shift, n in ((0.0, 4), (1.5, 4), (3.0, 2), (0.5, 4)):  # fewer agents, then more again: nothing left over
        states, present, radii, gamma, route = scene(shift, n)
        r.draw(states, present, radii, gamma, route, title=f"t = {shift:.1f} s", ego=0)
        fast = r.rgb()
        np.testing.assert_array_equal(fast, full_redraw(r))
        artists = artists or len(r.axes.get_children())  # the first frame made the agents' artists
        assert r.figure is figure and len(r.axes.get_children()) == artists
        fresh = renderer()
        fresh.draw(states, present, radii, gamma, route, title=f"t = {shift:.1f} s", ego=0)
        np.testing.assert_array_equal(fast, fresh.rgb())


def test_the_host_frame_shows_the_time_in_seconds_and_marks_the_ego_by_id():
    states, present, radii, gamma, route = scene()
    state = SimpleNamespace(states=states, present=present, radii=radii, route=route, time=25,
                            agent_id=np.array([7, 3, 9, -1]))
    host = HostRenderer(SimpleNamespace(extent=CORRIDOR_EXTENT), GAMMA_RANGE, 10, 0.1, dt=0.1)
    frame = host.render("rgb_array", state, lambda s: gamma, ego_id=3)
    assert frame.shape == (192, 480, 3)
    assert host._renderer._title.get_text() == "t = 2.5 s"
    assert host._renderer._ego_ring.get_visible() and host._renderer._ego_ring.center == (states[1, 0], states[1, 1])
    host.render("rgb_array", state, lambda s: gamma, ego_id=4)  # no agent with that id: nothing marked
    assert not host._renderer._ego_ring.get_visible()
