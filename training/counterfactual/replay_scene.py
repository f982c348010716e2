"""Scenes to replay (``resp counterfactual``, ``resp data scene``): recorded cache scenes and scene files.

Scenes (``load_replay_scene``):

- ``CACHE:INDEX``: scene ``INDEX`` of a real-data cache (``resp data interaction``), simulated in the scene's ego
  frame. Each agent's route is its recorded future path from T (``route_waypoints`` points subsampled from the
  observed future positions), extended ``ROUTE_EXTENSION`` m along its final direction (its yaw at T if it does
  not move) so that no agent leaves during the replay. Its desired speed is its mean recorded speed over the
  observed future; ``desired_gain`` is the cache's. The recorded history before T seeds the learned policies'
  history, and the recorded control at T is what the ``posterior`` mode conditions on. Agents are named by their
  recorded ``track_id``. Routes follow the recorded track for ``route_frames`` steps (default: the cache's
  horizon; longer replays read further along the recorded tracks than the cache's scenes hold), with
  ``route_waypoints(route_frames)`` waypoints. Each agent's *reference* point (``delay_s`` of
  ``training.counterfactual.outcomes``) is the end of its recorded path over the cache's horizon (3 s by
  default): its recorded position at T + horizon, or its last observed one if the track ends sooner.
- ``FILE.npz``: a saved scene (``save_scene_file``), the format below. Agents are named by ``str(agent_id)``.

Scene file format (``SCENE_FORMAT`` ``"resp.scene"``, version 1; a NumPy ``.npz`` without pickles; ``N`` slots,
``W`` route waypoints, ``T`` history steps):

- ``format`` (0-d str), ``format_version`` (0-d int), ``dt`` (0-d float, s), ``desired_gain`` (0-d float);
- the ``resp_env.types.Scene`` fields: ``states (N, 4)``, ``present (N,)``, ``radii (N,)``, ``route (N, W, 2)``,
  ``desired_speed (N,)``, ``u_des (N, 2)``, ``agent_id (N,)`` (ints, -1 for empty slots);
- optional history before the scene's state (for learned policies): ``history_states (T, N, 4)``,
  ``history_heading (T, N)``, ``history_mask (T, N)``, ``agent_type (N,)``;
- optional ``control (N, 2)``: the observed control at the scene's state (world frame), for ``posterior``;
- optional ``reference (N, 2)``: each agent's reference point for arrival times (NaN rows: none); without it
  the route's last waypoint is the reference.
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import jax
import numpy as np

from agents.policies import History
from resp_env.atomic import atomic_write_bytes
from resp_env.file_format import check_header, read_npz, require_keys
from resp_env.types import Scene
from training.data.scenes import materialize
from training.data.cache import load_scene_set
from training.data.scenes import DT

SCENE_FORMAT = "resp.scene"
SCENE_FORMAT_VERSION = 1
ROUTE_WAYPOINTS = 8  # waypoints of a route over the cache's 3 s horizon; longer routes get one per 0.5 s
ROUTE_EXTENSION = 50.0
MIN_MOVE = 0.5  # m: a recorded path shorter than this gives no direction
SCENE_FIELDS = ("states", "present", "radii", "route", "desired_speed", "u_des", "agent_id")


@dataclasses.dataclass
class ReplayScene:
    """A scene to replay: ``scene`` (NumPy ``Scene`` of N slots), optional ``history`` before it, optional observed
    ``control (N, 2)``, ``labels`` (agent name per slot, ``""`` for empty slots), ``dt``, ``desired_gain``, and the
    recorded future ``future (H, N, 2)``/``future_mask (H, N)`` when there is one (drawn in plots), each
    agent's ``reference (N, 2)`` point for arrival times, named by ``reference_name``, and the scene's ``frame``
    in the world (``[x, y, yaw]``; a road profile is looked up in world coordinates).

    ``world_positions`` / ``world_headings`` map the scene's start back to the world frame."""

    scene: Scene
    labels: list[str]
    dt: float
    desired_gain: float
    source: str
    history: History | None = None
    control: np.ndarray | None = None
    future: np.ndarray | None = None
    future_mask: np.ndarray | None = None
    reference: np.ndarray | None = None
    reference_name: str = "the end of the route"
    frame: np.ndarray | None = None  # (3,) [x, y, yaw] of the scene's frame in the world (None: it is the world's)

    @property
    def n_slots(self) -> int:
        return int(np.asarray(self.scene.present).shape[0])

    def world_positions(self) -> np.ndarray:
        """``(N, 2)`` the agents' start positions in the world frame."""
        xy = np.asarray(self.scene.states, np.float64)[:, :2]
        if self.frame is None:
            return xy
        c, s = np.cos(self.frame[2]), np.sin(self.frame[2])
        return np.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], -1) + self.frame[:2]

    def world_headings(self) -> np.ndarray:
        """``(N,)`` the direction (rad, world frame) from each agent's start to its first route waypoint ahead."""
        route = np.asarray(self.scene.route, np.float64)
        ahead = route[:, 1] - np.asarray(self.scene.states, np.float64)[:, :2]
        return np.arctan2(ahead[:, 1], ahead[:, 0]) + (0.0 if self.frame is None else self.frame[2])


# -- scene files -----------------------------------------------------------------------------------------------
def save_scene_file(path: str | Path, replay: ReplayScene) -> Path:
    """Write ``replay`` in the scene file format (module docstring), atomically."""
    arrays = {name: np.asarray(getattr(replay.scene, name)) for name in SCENE_FIELDS}
    arrays.update(format=np.asarray(SCENE_FORMAT), format_version=np.asarray(SCENE_FORMAT_VERSION),
                  dt=np.asarray(replay.dt), desired_gain=np.asarray(replay.desired_gain))
    if replay.history is not None:
        arrays.update(history_states=np.asarray(replay.history.states), history_heading=np.asarray(replay.history.heading),
                      history_mask=np.asarray(replay.history.mask), agent_type=np.asarray(replay.history.agent_type))
    if replay.control is not None:
        arrays["control"] = np.asarray(replay.control)
    if replay.reference is not None:
        arrays["reference"] = np.asarray(replay.reference, np.float32)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return atomic_write_bytes(path, buffer.getvalue())


def load_scene_file(path: str | Path) -> ReplayScene:
    """Read a scene file; malformed files raise ``ValueError`` naming the file and the problem."""
    path = Path(path)
    what = "resp scene file"
    data = read_npz(path, what)
    header = {name: data[name].item() for name in ("format", "format_version") if name in data and data[name].ndim == 0}
    check_header(path, header, SCENE_FORMAT, SCENE_FORMAT_VERSION, what)
    require_keys(path, data, SCENE_FIELDS + ("dt", "desired_gain"), what)
    n = data["states"].shape[0]
    expected = {"states": (n, 4), "present": (n,), "radii": (n,), "desired_speed": (n,), "u_des": (n, 2), "agent_id": (n,)}
    for name, shape in expected.items():
        if data[name].shape != shape:
            raise ValueError(f"{path}: {name} has shape {data[name].shape}, expected {shape}")
    if data["route"].ndim != 3 or data["route"].shape[0] != n or data["route"].shape[2] != 2:
        raise ValueError(f"{path}: route has shape {data['route'].shape}, expected ({n}, W, 2)")
    for name in ("states", "radii", "route", "desired_speed", "u_des"):
        bad = ~np.isfinite(data[name]) & np.asarray(data["present"], bool).reshape((n,) + (1,) * (data[name].ndim - 1))
        if bad.any():
            raise ValueError(f"{path}: {name} has non-finite values for present agents")
    scene = Scene(
        states=data["states"].astype(np.float32), present=data["present"].astype(bool),
        radii=data["radii"].astype(np.float32), route=data["route"].astype(np.float32),
        desired_speed=data["desired_speed"].astype(np.float32), u_des=data["u_des"].astype(np.float32),
        agent_id=np.where(data["present"], data["agent_id"], -1).astype(np.int32),
    )
    history = None
    if "history_states" in data:
        history = History(
            states=data["history_states"].astype(np.float32), heading=data["history_heading"].astype(np.float32),
            mask=data["history_mask"].astype(bool), agent_type=data["agent_type"].astype(np.int32),
            agent_id=scene.agent_id,
        )
    labels = [str(int(i)) if p else "" for i, p in zip(scene.agent_id, scene.present)]
    if "reference" in data:
        if data["reference"].shape != (n, 2):
            raise ValueError(f"{path}: reference has shape {data['reference'].shape}, expected ({n}, 2)")
        reference, reference_name = data["reference"].astype(np.float64), "the end of the recorded path"
    else:
        reference, reference_name = scene.route[:, -1].astype(np.float64), "the end of the route"
    return ReplayScene(scene=scene, labels=labels, dt=float(data["dt"]), desired_gain=float(data["desired_gain"]),
                       source=str(path), history=history,
                       control=data["control"].astype(np.float32) if "control" in data else None,
                       reference=reference, reference_name=reference_name)


# -- recorded scenes -------------------------------------------------------------------------------------------
def _route_from_future(position: np.ndarray, future: np.ndarray, yaw: float, n_waypoints: int) -> np.ndarray:
    """``(W, 2)`` waypoints: the current position, the observed future path subsampled, then an extension."""
    path = np.concatenate([position[None], future])
    picks = np.linspace(0, len(path) - 1, n_waypoints - 1).round().astype(int)
    waypoints = path[picks]
    tail = path[-1] - path[max(len(path) - 4, 0)]
    if np.linalg.norm(tail) < MIN_MOVE:
        tail = path[-1] - path[0]
    direction = tail / np.linalg.norm(tail) if np.linalg.norm(tail) >= MIN_MOVE else np.array([np.cos(yaw), np.sin(yaw)])
    return np.concatenate([waypoints, (path[-1] + ROUTE_EXTENSION * direction)[None]]).astype(np.float32)


def route_waypoints(route_frames: int) -> int:
    """Waypoints of a route over ``route_frames`` recorded steps: ``ROUTE_WAYPOINTS`` up to 3 s, then one per
    0.5 s (turns stay turns)."""
    return max(ROUTE_WAYPOINTS, int(route_frames) // 5 + 2)


def replay_from_sample(sample, labels: list[str], dt: float, desired_gain: float, source: str,
                       n_waypoints: int = ROUTE_WAYPOINTS, reference_frames: int | None = None) -> ReplayScene:
    """A ``ReplayScene`` from one (unbatched, NumPy) ``SceneSample``, in its ego frame (module docstring). Each
    agent's reference is its recorded position ``reference_frames`` steps ahead (default: the whole future), or
    its last observed one."""
    present = np.asarray(sample.present, bool)
    states = np.asarray(sample.states, np.float32)
    n = present.shape[0]
    yaw = np.asarray(sample.history)[-1, :, 5]
    route = np.zeros((n, n_waypoints, 2), np.float32)
    speed = np.zeros(n, np.float32)
    future, future_mask = np.asarray(sample.future), np.asarray(sample.future_mask, bool)
    reference = np.full((n, 2), np.nan)
    horizon = future.shape[0] if reference_frames is None else min(int(reference_frames), future.shape[0])
    for i in np.flatnonzero(present):
        # The observed prefix of the future (the track may end, or have a gap, inside the horizon).
        mask_i = future_mask[:, i]
        n_observed = len(mask_i) if mask_i.all() else int(np.argmin(mask_i))
        prefix = future[:n_observed, i]
        route[i] = _route_from_future(states[i, :2], prefix, float(yaw[i]), n_waypoints)
        if len(prefix):
            travelled = np.linalg.norm(np.diff(np.concatenate([states[i, None, :2], prefix]), axis=0), axis=-1).sum()
            speed[i] = travelled / (len(prefix) * dt)
            reference[i] = prefix[min(horizon, len(prefix)) - 1]
        else:
            speed[i] = np.linalg.norm(states[i, 2:])
    history = np.asarray(sample.history)
    recorded = History(
        states=history[:-1, :, 1:5].astype(np.float32), heading=history[:-1, :, 5].astype(np.float32),
        mask=np.asarray(sample.history_mask, bool)[:-1], agent_type=history[-1, :, 0].astype(np.int32),
        agent_id=np.where(present, np.arange(n), -1).astype(np.int32),
    )
    scene = Scene(states=states, present=present, radii=np.asarray(sample.radii, np.float32), route=route,
                  desired_speed=speed, u_des=np.zeros((n, 2), np.float32),
                  agent_id=np.where(present, np.arange(n), -1).astype(np.int32))
    return ReplayScene(scene=scene, labels=labels, dt=dt, desired_gain=desired_gain, source=source, history=recorded,
                       control=np.asarray(sample.u, np.float32), future=future, future_mask=future_mask,
                       reference=reference, reference_name="the end of the recorded path",
                       frame=np.array([*np.asarray(sample.ego_origin, np.float64), float(sample.ego_yaw)]))


def materialize_rows(scene_set, rows: np.ndarray, route_frames: int | None = None):
    """``SceneSample`` (NumPy) of scenes given by their slot rows ``rows (S, n_max)`` (the cache's own
    ``scene_rows`` or pair scenes built elsewhere), with ``max(cache horizon, route_frames)`` recorded future
    steps."""
    horizon = max(scene_set.config.horizon, int(route_frames or 0))
    custom = dataclasses.replace(scene_set, scene_rows=np.asarray(rows), split=np.ones(len(rows), scene_set.split.dtype),
                                 config=dataclasses.replace(scene_set.config, horizon=horizon))
    return materialize(custom, np.arange(len(rows)))


def row_labels(scene_set, rows: np.ndarray) -> list[str]:
    """Recorded track id of each slot row (``""`` for -1)."""
    table = scene_set.table
    return [str(table.track_id[table.track[r]]) if r >= 0 else "" for r in rows]


def load_cache_scene(path: str | Path, index: int, route_frames: int | None = None) -> ReplayScene:
    """Scene ``index`` of a real-data cache as a ``ReplayScene`` (labels: the recorded track ids; routes over
    ``route_frames`` recorded steps, module docstring)."""
    scene_set = load_scene_set(path)
    if not 0 <= index < scene_set.n_scenes:
        raise ValueError(f"{path}: scene index {index} out of range (the cache has {scene_set.n_scenes} scenes)")
    frames = max(scene_set.config.horizon, int(route_frames or 0))
    rows = scene_set.scene_rows[index:index + 1]
    sample = jax.tree_util.tree_map(lambda x: x[0], materialize_rows(scene_set, rows, frames))
    return replay_from_sample(sample, scene_set.agent_labels(index), DT, float(scene_set.config.desired_gain),
                              f"{path}:{index}", route_waypoints(frames), reference_frames=scene_set.config.horizon)


def load_replay_scene(spec: str, route_frames: int | None = None) -> ReplayScene:
    """``CACHE:INDEX`` (a real-data cache and a scene index; routes over ``route_frames`` recorded steps) or a
    scene file path."""
    head, sep, tail = spec.rpartition(":")
    if sep and tail.isdigit() and Path(head).is_file():
        return load_cache_scene(head, int(tail), route_frames)
    if not Path(spec).is_file():
        raise FileNotFoundError(f"{spec}: no such scene file (or CACHE:INDEX with an existing cache)")
    return load_scene_file(spec)


