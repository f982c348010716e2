"""Recorded tracks -> fixed-shape, ego-centred training scenes (``resp_env.sample.SceneSample``).

A scene exists for every frame T and every agent (the ego) observed at T: the ego in slot 0 and its
``n_max - 1`` nearest agents (L2 distance at T, same recording) in slots 1.., nearest first, padded with empty
slots. Per slot: ``history`` steps T-history+1..T (masks for steps the agent was not observed), the control at T,
its disc radius, and ``horizon`` ground-truth future positions T+1..T+horizon (masked likewise). Features and the
ego frame come from ``resp_env.features.observe_scene``, the function learned policies use online.

Control at T (``row_controls``): the forward difference ``(v_{T+1} - v_T) / dt`` of the recorded velocities,
which is the exact inverse of ``resp_env.dynamics.step`` (the control that, held for dt, produces the next
recorded velocity). At a track's last frame before its end or a gap, the backward difference. Rows with neither
neighbour frame (isolated single frames) have no control and are skipped (``isolated_frame``). Optional
smoothing: a centred moving average of ``accel_window`` (odd) forward differences within each contiguous run.
Default 1 (none): the dataset's velocities are already smoothed by its tracker (wider windows barely move the
|a| percentiles: docs/measured.md).

Radii (``agent_radius``): vehicles get half their width (``radius_mode="half_width"``, default) - the largest
disc inside the footprint. Queued cars are a few metres apart centre to centre, and the CBF needs
``b = |dp|^2 - (r_i + r_j)^2 >= 0`` at recorded states: half-width discs fit between queued cars, while covering
discs (``"covering"``, half the diagonal) overlap in a few pairs (the slack absorbs those; the figures of the
sample recording: docs/measured.md). ``"equal_area"`` is the
inflated disc of the footprint's area (1.6 m for a 4.5 m x 1.8 m car; ``resp_env.geometry``). Pedestrians/bicycles (and
vehicles without a size) get ``pedestrian_radius`` (default 0.5 m).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np
from training.progress import progress_bar

from resp_env.desired import DESIRED_POLICIES, ROAD_PROFILE, DesiredPolicy
from resp_env.free_flow import FreeFlowProfile
from resp_env.features import nearest_slots, observe_scene
from resp_env.geometry import disc_radius
from resp_env.sample import AGENT_TYPE_PEDESTRIAN, SceneSample
from training.data.desired import with_desired
from training.data.interaction import (
    ReadSummary,
    TrackTable,
    recording_of_file,
)
from training.data.split import SPLIT_NAMES, SplitConfig, split_scenes
from training.data.track_schema import FRAME_S
from training.data.routes import paths_ahead
from training.data.free_flow import fit_free_flow

if TYPE_CHECKING:
    from training.data.routes import TrackRoutes

AGENT_TYPE_POLICIES = ("vehicle_egos", "vehicles_only", "all")
RADIUS_MODES = ("half_width", "equal_area", "covering")  # single-disc kinds of resp_env.geometry
DT = FRAME_S


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """How scenes are cut from tracks (recorded in every cache's metadata).

    ``desired_speed``: ``None`` for the scene's maximum observed speed over its history window (the paper's
    default), else a fixed value in m/s; ignored by ``desired_policy="free_flow"``, whose per-agent speeds come
    from the road profile fitted on the train split (``training.data.free_flow``, kept in the metadata).
    ``agent_types``: who may be an ego and who is read at all -
    ``"vehicle_egos"`` (default: scenes only for vehicle egos; pedestrians and bicycles stay in the scenes as
    neighbours, because a car yielding to a pedestrian is part of the interaction), ``"vehicles_only"``
    (pedestrian/bicycle rows dropped entirely, counted as skipped ``agent_type_excluded``) or ``"all"``.
    ``recent_window``: steps used for the recent acceleration / yaw rate of the desired context.
    ``route_path``: which path of a cache with routes (``training.data.routes``) the scene samples carry:
    ``"driven"`` (default: the lanelet route the track drove, known in analysis and counterfactual replays) or
    ``"causal"`` (chosen from the history alone at T: use it for prediction metrics).
    """

    n_max: int = 6
    history: int = 30
    horizon: int = 30
    accel_window: int = 1
    recent_window: int = 3
    radius_mode: str = "half_width"
    pedestrian_radius: float = 0.5
    desired_policy: str = "linear_feedback"
    desired_speed: float | None = None
    desired_gain: float = 0.5
    agent_types: str = "vehicle_egos"
    route_path: str = "driven"

    def __post_init__(self) -> None:
        if self.route_path not in ("driven", "causal"):
            raise ValueError(f"unknown route_path {self.route_path!r}; choose driven or causal")
        if self.agent_types not in AGENT_TYPE_POLICIES:
            raise ValueError(f"unknown agent_types {self.agent_types!r}; choose one of {', '.join(AGENT_TYPE_POLICIES)}")
        if self.desired_policy not in DESIRED_POLICIES:
            raise ValueError(f"unknown desired policy {self.desired_policy!r}; choose one of {', '.join(DESIRED_POLICIES)}")
        if self.radius_mode not in RADIUS_MODES:
            raise ValueError(f"unknown radius_mode {self.radius_mode!r}; choose one of {', '.join(RADIUS_MODES)}")
        if self.accel_window < 1 or self.accel_window % 2 == 0:
            raise ValueError(f"accel_window must be a positive odd number, got {self.accel_window}")
        if self.n_max < 1 or self.history < 2 or self.horizon < 1 or self.recent_window < 1:
            raise ValueError(f"n_max >= 1, history >= 2, horizon >= 1 and recent_window >= 1 required: {self}")


def row_controls(table: TrackTable, accel_window: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """World-frame acceleration per row ``(R, 2)`` and which rows have one ``(R,)`` (see the module docstring)."""
    vel = np.stack([table.vx, table.vy], -1)
    accel = np.zeros_like(vel)
    has = np.zeros(table.n_rows, bool)
    for start, stop in zip(*table.runs()):
        if stop - start < 2:
            continue
        forward = np.diff(vel[start:stop], axis=0) / DT
        if accel_window > 1:
            half = accel_window // 2
            cum = np.concatenate([np.zeros((1, 2)), np.cumsum(forward, axis=0)])
            idx = np.arange(len(forward))
            lo, hi = np.maximum(idx - half, 0), np.minimum(idx + half + 1, len(forward))
            forward = (cum[hi] - cum[lo]) / (hi - lo)[:, None]
        accel[start:stop - 1] = forward
        accel[stop - 1] = forward[-1]
        has[start:stop] = True
    return accel, has


def agent_radius(table: TrackTable, config: SceneConfig) -> np.ndarray:
    """Disc radius per row ``(R,)`` (m), see the module docstring and ``resp_env.geometry``."""
    radius = disc_radius(table.length, table.width, config.radius_mode, config.pedestrian_radius)
    use_default = (table.row_agent_type == AGENT_TYPE_PEDESTRIAN) | ~np.isfinite(radius)
    return np.where(use_default, config.pedestrian_radius, radius)


@dataclasses.dataclass(frozen=True)
class SceneSet:
    """Scenes as indices into their tracks; ``samples()`` materialises ``SceneSample`` arrays.

    ``table``: usable rows (R); ``control (R, 2)``: world acceleration per row; ``radius (R,)``;
    ``scene_rows (S, n_max)``: row of each slot at T (-1 empty; slot 0 the ego); ``split (S,)``: 0 train, 1 test;
    ``metadata``: JSON-able dict (config, desired policy, split, skipped summary, sources; ``map`` and ``routes``
    when built on a map); ``routes``: the tracks' lanelet routes (``training.data.routes.TrackRoutes``) or ``None``
    (no map: scenes carry no paths).
    """

    table: TrackTable
    control: np.ndarray
    radius: np.ndarray
    scene_rows: np.ndarray
    split: np.ndarray
    config: SceneConfig
    metadata: dict
    routes: "TrackRoutes | None" = None

    @property
    def desired(self) -> DesiredPolicy:
        """The desired policy the scenes' ``u_des`` come from: the config's name and gain, and for ``free_flow`` /
        ``lane_following`` the road profile fitted on the train split (stored in the metadata when the cache was
        built) and its gain."""
        stored = self.metadata.get("free_flow_profile") if self.config.desired_policy in ROAD_PROFILE else None
        profile = None if stored is None else FreeFlowProfile.from_json(stored)
        return DesiredPolicy(self.config.desired_policy, profile.gain if profile else self.config.desired_gain, profile)

    @property
    def n_scenes(self) -> int:
        return int(self.scene_rows.shape[0])

    def agent_labels(self, index: int) -> list[str]:
        """The recorded track id of each agent slot of scene ``index`` (ego first; ``""`` for empty slots): the
        names ``resp counterfactual --agent`` takes."""
        table = self.table
        return [str(table.track_id[table.track[r]]) if r >= 0 else "" for r in self.scene_rows[index]]

    def indices(self, split: str | None = None) -> np.ndarray:
        """Scene indices of ``"train"``, ``"test"`` or all (``None``)."""
        if split is None:
            return np.arange(self.n_scenes)
        if split not in SPLIT_NAMES:
            raise ValueError(f"unknown split {split!r}; choose train or test")
        return np.flatnonzero(self.split == SPLIT_NAMES[split])

    def scene_frame(self) -> np.ndarray:
        return self.table.frame[self.scene_rows[:, 0]]

    def scene_recording(self) -> np.ndarray:
        return recording_of_file(self.table.files)[self.table.row_source[self.scene_rows[:, 0]]]

    def scene_paths(self, scene_idx: np.ndarray, choice: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World-frame paths of every slot of the scenes ``scene_idx (S,)``: ``(S, n_max, W, 2)`` and a validity mask
        ``(S, n_max)`` (False for empty slots and agents without a route); ``choice`` ``"driven"`` / ``"causal"``
        (default ``config.route_path``). Requires ``routes``."""
        if self.routes is None:
            raise ValueError("this scene set has no routes (built without a map)")
        rows = self.scene_rows[np.asarray(scene_idx)]
        return self.routes.row_paths(rows, self.table, choice or self.config.route_path)

    def samples(self, split: str | None = None, indices: np.ndarray | None = None, progress: bool = False,
                chunk: int = 4096) -> SceneSample:
        """Materialise scenes (a split, or explicit ``indices``) as a ``SceneSample`` of NumPy arrays with a
        leading scene axis (float32 / bool)."""
        idx = self.indices(split) if indices is None else np.asarray(indices)
        parts = [materialize(self, idx[i:i + chunk]) for i in
                 progress_bar(range(0, max(len(idx), 1), chunk), desc="scenes", disable=not progress)]
        return concatenate_samples(parts)


def concatenate_samples(parts: list[SceneSample]) -> SceneSample:
    import jax

    return jax.tree_util.tree_map(lambda *leaves: np.concatenate(leaves, axis=0), *parts)


def _window_rows(scene_set: SceneSet, scene_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row of each slot at every step T-history+1..T+horizon: ``(S, history + horizon, N)``, -1 where unobserved."""
    table, cfg = scene_set.table, scene_set.config
    rows_t = scene_set.scene_rows[scene_idx]
    filled = rows_t >= 0
    safe_rows = np.where(filled, rows_t, 0)
    track = table.track[safe_rows]
    frame_t = table.frame[rows_t[:, 0]]
    first = int(table.frame.min()) - cfg.history
    span = int(table.frame.max()) - first + cfg.horizon + 1
    keys = table.track * span + (table.frame - first)  # increasing: rows are sorted by (track, frame)
    offsets = np.arange(-cfg.history + 1, cfg.horizon + 1)
    query = track[:, None, :] * span + (frame_t[:, None, None] + offsets[None, :, None] - first)
    pos = np.minimum(np.searchsorted(keys, query), len(keys) - 1)
    found = (keys[pos] == query) & filled[:, None, :]
    return np.where(found, pos, -1), safe_rows


def materialize(scene_set: SceneSet, scene_idx: np.ndarray) -> SceneSample:
    """``SceneSample`` (NumPy, float32) of the scenes ``scene_idx (S,)``."""
    table, cfg = scene_set.table, scene_set.config
    rows, rows_t = _window_rows(scene_set, scene_idx)
    mask = rows >= 0
    safe = np.where(mask, rows, 0)
    states = np.stack([table.x[safe], table.y[safe], table.vx[safe], table.vy[safe]], -1)
    hist, fut = slice(0, cfg.history), slice(cfg.history, None)
    filled = scene_set.scene_rows[scene_idx] >= 0
    sample = observe_scene(
        states[:, hist],
        table.psi[safe[:, hist]],
        mask[:, hist],
        np.where(filled, table.row_agent_type[rows_t], 0),
        np.where(filled, scene_set.radius[rows_t], 0.0),
        desired=DesiredPolicy(cfg.desired_policy, cfg.desired_gain),  # a road profile is applied below
        desired_speed=cfg.desired_speed,
        recent_window=cfg.recent_window,
        dt=DT,
        control=np.where(filled[..., None], scene_set.control[rows_t], 0.0),
        future=states[:, fut, :, :2],
        future_mask=mask[:, fut],
    )
    import jax

    sample = jax.tree_util.tree_map(
        lambda a: np.asarray(a) if np.asarray(a).dtype == bool else np.asarray(a, np.float32), sample
    )
    if scene_set.routes is not None and _SAMPLE_HAS_PATH:
        sample = _with_paths(sample, scene_set, scene_idx, rows_t)
    policy = scene_set.desired
    if policy.profile is not None or policy.follows_path:  # road speeds (train split's profile), path headings
        sample = with_desired(sample, policy)
    return sample


_SAMPLE_HAS_PATH = "path" in {field.name for field in dataclasses.fields(SceneSample)}


def _with_paths(sample: SceneSample, scene_set: SceneSet, scene_idx: np.ndarray, rows_t: np.ndarray) -> SceneSample:
    """``sample`` with ``path (S, N, W, 2)`` / ``path_mask (S, N, W)``: each slot's route (``config.route_path``)
    from 2 m behind the agent at T to its end (``training.data.routes.paths_ahead``), in the ego frame."""
    world, valid = scene_set.scene_paths(scene_idx)
    table = scene_set.table
    safe = np.maximum(rows_t, 0)
    positions = np.stack([table.x[safe], table.y[safe]], -1)
    s, n, w, _ = world.shape
    ahead = paths_ahead(world.reshape(s * n, w, 2), positions.reshape(s * n, 2)).reshape(s, n, w, 2)
    yaw = np.asarray(sample.ego_yaw, np.float64)
    cos, sin = np.cos(yaw)[:, None, None], np.sin(yaw)[:, None, None]
    rel = ahead - np.asarray(sample.ego_origin, np.float64)[:, None, None, :]
    local = np.stack([cos * rel[..., 0] + sin * rel[..., 1], -sin * rel[..., 0] + cos * rel[..., 1]], -1)
    mask = np.broadcast_to(valid[..., None], (s, n, w))
    return dataclasses.replace(sample, path=np.where(mask[..., None], local, 0.0).astype(np.float32),
                               path_mask=mask.copy())


def scene_index(table: TrackTable, radius: np.ndarray, n_max: int, progress: bool = False) -> tuple[np.ndarray, dict]:
    """Slots of every (frame, ego) scene: ``(S, n_max)`` rows (ego first, then nearest; -1 empty), and counts of
    agents left out beyond ``n_max`` and of agent pairs whose discs overlap at T (per frame, not per scene)."""
    recording = recording_of_file(table.files)[table.row_source]
    order = np.lexsort((table.track, table.frame, recording))
    key = recording[order] * (int(table.frame.max()) + 1) + table.frame[order]
    bounds = np.flatnonzero(np.diff(key)) + 1
    starts, stops = np.r_[0, bounds], np.r_[bounds, len(order)]
    out = np.full((table.n_rows, n_max), -1, np.int64)
    beyond = 0
    overlapping = 0
    agents_per_frame = np.zeros(len(starts), np.int64)
    for g, (start, stop) in enumerate(progress_bar(zip(starts, stops), total=len(starts), desc="scenes", disable=not progress)):
        rows = order[start:stop]
        m = len(rows)
        agents_per_frame[g] = m
        positions = np.stack([table.x[rows], table.y[rows]], -1)
        slots = nearest_slots(positions, np.ones(m, bool), np.arange(m), n_max)
        out[rows] = np.where(slots >= 0, rows[np.maximum(slots, 0)], -1)
        beyond += max(m - n_max, 0) * m
        if m > 1:
            i, j = np.triu_indices(m, 1)
            dist = np.hypot(*(positions[i] - positions[j]).T)
            overlapping += int((dist < radius[rows][i] + radius[rows][j]).sum())
    counts = {
        "agents_beyond_n_max": int(beyond),
        "overlapping_pairs_at_T": int(overlapping),
        "frames": int(len(starts)),
        "agents_per_frame_mean": float(agents_per_frame.mean()) if len(starts) else 0.0,
        "agents_per_frame_max": int(agents_per_frame.max()) if len(starts) else 0,
    }
    return out, counts


def build_scene_set(
    table: TrackTable,
    summary: ReadSummary,
    config: SceneConfig = SceneConfig(),
    split_config: SplitConfig = SplitConfig(),
    progress: bool = False,
) -> SceneSet:
    """Scenes of every (frame, ego) of ``table``, split into train/test; the metadata records everything skipped.

    Row accounting: ``rows_read = rows_used + sum(skipped row reasons)``; every used row is one ego scene, of
    which ``split_boundary`` are excluded by the split and ``non_vehicle_ego`` by ``config.agent_types``.
    """
    controls, has_control = row_controls(table, config.accel_window)
    skipped = dict(summary.skipped)
    examples = dict(summary.skipped_examples)
    n_isolated = int((~has_control).sum())
    if n_isolated:
        skipped["isolated_frame"] = n_isolated
        examples["isolated_frame"] = [f"{table.files[table.row_source[r]]}:{table.line[r]}"
                                      for r in np.flatnonzero(~has_control)[:10]]
    rows_read = summary.rows_read
    row_skips = sum(count for reason, count in skipped.items() if reason != "blank_line")  # blank lines hold no row
    if rows_read != int(has_control.sum()) + row_skips:
        raise RuntimeError(f"row accounting broken: read {rows_read}, used {int(has_control.sum())}, skipped {skipped}")
    keep = has_control
    if config.agent_types == "vehicles_only":
        pedestrian = table.row_agent_type == AGENT_TYPE_PEDESTRIAN
        if pedestrian.any():
            skipped["agent_type_excluded"] = int((pedestrian & has_control).sum())
            examples["agent_type_excluded"] = [f"{table.files[table.row_source[r]]}:{table.line[r]}"
                                               for r in np.flatnonzero(pedestrian & has_control)[:10]]
        keep = has_control & ~pedestrian
    table = table.select(keep)  # tracks are kept as they are
    controls = controls[keep]
    radius = agent_radius(table, config)
    rows, counts = scene_index(table, radius, config.n_max, progress)
    recording = recording_of_file(table.files)[table.row_source]
    frames = {int(r): (int(table.frame[recording == r].min()), int(table.frame[recording == r].max()))
              for r in np.unique(recording)}
    labels, split_info = split_scenes(recording[rows[:, 0]], table.frame[rows[:, 0]], frames,
                                      config.history, config.horizon, split_config)
    non_vehicle_ego = np.zeros(len(labels), bool)
    if config.agent_types == "vehicle_egos":
        non_vehicle_ego = table.row_agent_type[rows[:, 0]] == AGENT_TYPE_PEDESTRIAN
    kept = (labels >= 0) & ~non_vehicle_ego
    split_info.update(n_train=int((kept & (labels == 0)).sum()), n_test=int((kept & (labels == 1)).sum()),
                      split_boundary=int((labels < 0).sum()))
    metadata = {
        "config": dataclasses.asdict(config),
        "desired": {"policy": config.desired_policy, "gain": config.desired_gain,
                    "desired_speed": "scene_max" if config.desired_speed is None else config.desired_speed},
        "split": split_info,
        "read": summary.to_json(),
        "skipped_rows": skipped,
        "skipped_examples": examples,
        "skipped_scenes": {"split_boundary": int((labels < 0).sum()),
                           "non_vehicle_ego": int((non_vehicle_ego & (labels >= 0)).sum())},
        "agent_types": config.agent_types,
        "rows_used": int(table.n_rows),
        "rows_read": int(rows_read),
        "scenes": counts | {"total": int(kept.sum())},
        "dt": DT,
    }
    scene_set = SceneSet(table=table, control=controls, radius=radius, scene_rows=rows[kept], split=labels[kept],
                         config=config, metadata=metadata)
    if config.desired_policy in ROAD_PROFILE:  # the road of the free_flow policy, from the train split only

        metadata["free_flow_profile"] = fit_free_flow(scene_set).to_json()
    return scene_set
