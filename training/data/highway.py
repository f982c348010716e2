"""highway-env intersection traffic recorded into the INTERACTION track-file layout.

``record_dataset(root, episodes, seed, config)`` runs highway-env's ``intersection-v0`` headless (no rendering, no
display) and writes every simulated frame of every vehicle to
``ROOT/recorded_trackfiles/<scenario>/vehicle_tracks_NNN.csv`` (one file per episode, NNN = episode index) with the
columns ``track_id, frame_id, timestamp_ms, agent_type, x, y, vx, vy, psi_rad, length, width``, so that
``training.data.interaction.read_scenario`` reads it unchanged, and ``highway_summary.json`` beside the files
(config, seeds, per-episode figures, crashes, gridlocks, dropped windows).

Simulation (highway-env 1.12.2, read from ``envs/intersection_env.py``, ``vehicle/kinematics.py``, ``behavior.py``):

- ``simulation_frequency = policy_frequency = 10`` Hz, so one integration step is one 100 ms INTERACTION frame and
  nothing happens between two recorded frames. The episode loop is ``IntersectionEnv.step`` without the ego's
  action, observation and reward: ``road.act()``, ``road.step(0.1)``, ``_clear_vehicles()``,
  ``_spawn_vehicle(p)``. highway-env tries one spawn per ``env.step``; its default 0.6 per step at its default
  1 Hz policy is kept as a rate: ``p = 0.6 / 10`` per 100 ms frame.
- The ego (an ``MDPVehicle`` that only executes meta-actions and never yields) is replaced at reset by an
  ``IDMVehicle`` built from it (``create_from``: same position, heading, speed, route), so every vehicle in the
  files follows the same IDM + lane-following law. It is recorded like any other vehicle
  (``ego_track_id`` in the summary) and leaves the scene by the same rule. The episode therefore never ends on an
  ego crash or arrival; it lasts ``duration_s``.
- The first frame is the state right after ``reset`` (highway-env has already simulated 3 s to populate the road).

What is recorded, and what highway-env itself logs:

- highway-env's ``Vehicle.velocity`` is ``speed * (cos psi, sin psi)``: it ignores the slip angle (a known gap noted in
  ``kinematics.py``), while positions move with ``speed * (cos(psi + beta), sin(psi + beta))``,
  ``beta = arctan(tan(steering) / 2)``, large in the turns (docs/measured.md). The files carry the *realised*
  velocity instead (with slip, from the steering that the step from this frame to the next applies), so that
  ``p[k+1] = p[k] + v[k] * 0.1`` holds exactly except at a collision, where highway-env adds an impact offset.
  This matches INTERACTION, whose velocities follow the positions; ``psi_rad`` is the body heading (wrapped to
  (-pi, pi]), which differs from the velocity direction by beta.
- ``vehicle.action["acceleration"]`` is the *commanded* acceleration (IDM, clipped to +-6 m/s^2). The realised one
  (the change of speed) equals it except for a crashed vehicle, whose command is replaced by ``-speed`` (braking
  to a stop with 1 s time constant) in ``clip_actions``. Neither goes into the files (the layout has no
  acceleration column): the real-data pipeline differentiates the recorded velocities, which include the
  centripetal part and the change of slip.
- Speeds are not clipped at 0: a stopped IDM vehicle closer than its desired gap creeps backwards (how far and
  how often: docs/measured.md). The files keep it as simulated.
- highway-env's world frame is a screen frame (its rendering draws y downwards, and traffic keeps right on screen),
  i.e. left-hand traffic in a y-up frame. The files negate y, vy and psi, a mirror image that makes the traffic
  right-hand in a y-up frame like the INTERACTION recordings; the dynamics are unchanged by the reflection.
- Track ids are 1, 2, ... per file, in order of first appearance; each vehicle object is tagged with its id
  (Python's ``id()`` is reused after a vehicle leaves). ``agent_type`` is ``car``; length and width are the
  vehicle's (5 m x 2 m).

Incidents (see ``detect_crashes``, ``detect_gridlocks``, ``incident_windows``):

- A crash is the frame at which highway-env's ``crashed`` flag (its polygon collision test) turns on for a
  vehicle; each such vehicle is linked to the nearest other crashed vehicle at that frame (its partner, or the
  wreck it hit), and each linked group is one crash. Crashed vehicles brake to a stop and stay on the road (highway-env never removes them).
- A gridlock is a run of at least ``gridlock_s`` (5 s) during which the intersection core (vehicles within
  ``gridlock_radius_m`` = 20 m of the centre: the conflict zone plus the first queued vehicle of each approach)
  is occupied and every vehicle in it moves slower than ``gridlock_speed_mps`` (0.5 m/s), i.e. nothing crosses.
  (Requiring *all* vehicles to stop never triggers: new arrivals keep driving up to the queues.)
- A window is the range of frames from ``window_margin_s`` (3 s) before an incident starts to 3 s after it ends
  (crash: its frame; gridlock: its run); overlapping windows merge. 3 s is the scene builder's history and
  future length, so with ``drop_incidents`` every frame kept has no incident frame in its 3 s history or 3 s
  future. Dropping removes all rows of a window (every vehicle); frame ids are kept, so tracks that span a
  window have a gap, which the reader's gap policy treats as unobserved steps.

Figures of a recording and the commands: ``docs/highway.md``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from resp_env.sample import AGENT_TYPE_VEHICLE
from training.data.export import export_rollout
from training.data.highway_config import SUMMARY_NAME, HighwayConfig  # noqa: F401  (re-exported)
from training.data.track_schema import FRAME_MS, FRAME_S, TRACK_COLUMNS, TrackRows
from training.run_folder import atomic_write_bytes
from training.run_folder import new_figure
from training.progress import progress_bar

SIMULATION_HZ = 10
ENV_ID = "intersection-v0"
PLOT_NAME = "highway_summary.png"
TRACK_TAG = "_resp_track_id"  # attribute set on each highway-env vehicle object: its track id in the file
CSV_HEADER = ",".join(TRACK_COLUMNS)


@dataclasses.dataclass(frozen=True)
class EpisodeRecording(TrackRows):
    """One episode, one row per (vehicle, frame), sorted by (track_id, frame_id). R rows.

    Row columns ``(R,)``: the kinematics of ``TrackRows``, ``track_id, frame_id`` int (ids from 1), ``crashed``
    highway-env's flag; ``ego_track_id`` the former ego; ``n_frames`` the episode's frames.
    """

    track_id: np.ndarray
    frame_id: np.ndarray
    crashed: np.ndarray
    ego_track_id: int
    n_frames: int

    ROW_FIELDS = ("track_id", "frame_id") + TrackRows.ROW_FIELDS + ("crashed",)


def _headless() -> None:
    # highway-env imports pygame even without rendering; with no display SDL needs the dummy drivers.
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")


def make_env(config: HighwayConfig):
    """The unwrapped highway-env ``intersection-v0`` at 10 Hz, without rendering."""
    _headless()
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the highway-env ids)

    env_config = {
        "simulation_frequency": SIMULATION_HZ,
        "policy_frequency": SIMULATION_HZ,
        "initial_vehicle_count": config.initial_vehicle_count,
        "spawn_probability": config.spawn_rate_per_s * FRAME_S,
        "duration": config.duration_s,
    }
    with warnings.catch_warnings():
        # gymnasium suggests intersection-v2 (ConnectedLaneIntersectionEnv); v0 is the one asked for and recorded.
        warnings.filterwarnings("ignore", message=".*out of date.*")
        return gym.make(ENV_ID, config=env_config, render_mode=None).unwrapped


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """Per-episode reset seeds: episode i of seed S is the same whatever the number of episodes."""
    root = np.random.SeedSequence(seed)
    return [int(np.random.SeedSequence(root.entropy, spawn_key=(i,)).generate_state(1)[0]) for i in range(episodes)]


def _replace_ego_by_idm(env) -> object:
    from highway_env import utils

    idm_class = utils.class_from_path(env.config["other_vehicles_type"])
    vehicles = env.road.vehicles
    ego = env.controlled_vehicles[0]
    follower = idm_class.create_from(ego)
    vehicles[vehicles.index(ego)] = follower
    env.controlled_vehicles = []
    return follower


def _realised_velocity(vehicle) -> tuple[float, float]:
    """Velocity of the coming 100 ms step, slip included (``Vehicle.step`` after ``clip_actions``)."""
    steering = 0.0 if vehicle.crashed else float(vehicle.action["steering"])
    beta = np.arctan(0.5 * np.tan(steering))
    return vehicle.speed * np.cos(vehicle.heading + beta), vehicle.speed * np.sin(vehicle.heading + beta)


def record_episode(env, seed: int, config: HighwayConfig, on_frame: Callable[[], None] | None = None) -> EpisodeRecording:
    """Reset ``env`` with ``seed`` and record ``config.n_frames`` frames; ``on_frame`` is called after each."""
    env.reset(seed=seed)
    ego = _replace_ego_by_idm(env)
    road = env.road
    spawn_probability = config.spawn_rate_per_s * FRAME_S
    next_id = 1
    rows: list[tuple] = []
    for frame in range(1, config.n_frames + 1):
        road.act()  # decide this frame's commands first, so the recorded velocity is the one the step applies
        for vehicle in road.vehicles:
            track = getattr(vehicle, TRACK_TAG, None)
            if track is None:
                track = next_id
                next_id += 1
                setattr(vehicle, TRACK_TAG, track)
            vx, vy = _realised_velocity(vehicle)
            rows.append((track, frame, vehicle.position[0], vehicle.position[1], vx, vy, vehicle.heading,
                         vehicle.LENGTH, vehicle.WIDTH, vehicle.crashed))
        if frame < config.n_frames:
            road.step(FRAME_S)
            env._clear_vehicles()
            env._spawn_vehicle(spawn_probability=spawn_probability)
        if on_frame is not None:
            on_frame()
    table = np.array([r[:9] for r in rows], dtype=np.float64).reshape(-1, 9)
    crashed = np.array([r[9] for r in rows], dtype=bool)
    order = np.lexsort((table[:, 1], table[:, 0]))
    table, crashed = table[order], crashed[order]
    psi = -table[:, 6]
    return EpisodeRecording(
        track_id=table[:, 0].astype(np.int64), frame_id=table[:, 1].astype(np.int64),
        x=table[:, 2], y=-table[:, 3], vx=table[:, 4], vy=-table[:, 5],
        psi=np.arctan2(np.sin(psi), np.cos(psi)), length=table[:, 7], width=table[:, 8], crashed=crashed,
        ego_track_id=int(getattr(ego, TRACK_TAG)), n_frames=config.n_frames,
    )


def detect_crashes(track_id: np.ndarray, frame_id: np.ndarray, crashed: np.ndarray, x: np.ndarray,
                   y: np.ndarray) -> list[dict]:
    """Crashes from the per-row crash flag. All inputs ``(R,)``, rows sorted by (track_id, frame_id).

    At each frame where some vehicles' flag turns on, each of them is linked to the nearest other crashed
    vehicle at that frame (its partner, or the wreck it hit); every linked group is one crash. Returns, sorted by
    frame, ``{"frame_id", "timestamp_ms", "track_ids"}``.
    """
    first_row = np.r_[True, track_id[1:] != track_id[:-1]]
    onset = crashed & ~(np.r_[False, crashed[:-1]] & ~first_row)
    events = []
    for frame in np.unique(frame_id[onset]):
        rows = np.flatnonzero(crashed & (frame_id == frame))
        group = {int(r): int(r) for r in rows}

        def find(r: int) -> int:
            while group[r] != r:
                r = group[r]
            return r

        for r in rows[onset[rows]]:
            others = rows[rows != r]
            if others.size:
                partner = others[np.argmin(np.hypot(x[others] - x[r], y[others] - y[r]))]
                group[find(int(r))] = find(int(partner))
        roots = {find(int(r)) for r in rows[onset[rows]]}
        for root in sorted(roots, key=lambda q: min(int(track_id[r]) for r in rows if find(int(r)) == q)):
            members = sorted(int(track_id[r]) for r in rows if find(int(r)) == root)
            events.append({"frame_id": int(frame), "timestamp_ms": int(frame) * FRAME_MS, "track_ids": members})
    return events


def detect_gridlocks(track_id: np.ndarray, frame_id: np.ndarray, x: np.ndarray, y: np.ndarray, vx: np.ndarray,
                     vy: np.ndarray, n_frames: int, config: HighwayConfig) -> list[dict]:
    """Gridlocks (module docstring) from positions and velocities ``(R,)``; frames are 1..n_frames.

    Returns ``{"start_frame", "end_frame", "duration_s", "track_ids"}`` (inclusive frames; the vehicles in the
    core during the run), sorted by start.
    """
    in_core = np.hypot(x, y) <= config.gridlock_radius_m
    moving = np.hypot(vx, vy) >= config.gridlock_speed_mps
    frames = np.arange(1, n_frames + 1)
    occupied = np.zeros(n_frames + 2, bool)
    flowing = np.zeros(n_frames + 2, bool)
    np.logical_or.at(occupied, frame_id[in_core], True)
    np.logical_or.at(flowing, frame_id[in_core & moving], True)
    stuck = (occupied & ~flowing)[frames]
    min_frames = int(round(config.gridlock_s / FRAME_S))
    events = []
    edges = np.diff(np.r_[0, stuck.astype(np.int8), 0])
    for start, stop in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
        if stop - start < min_frames:
            continue
        first, last = int(frames[start]), int(frames[stop - 1])
        members = in_core & (frame_id >= first) & (frame_id <= last)
        events.append({"start_frame": first, "end_frame": last, "duration_s": round((last - first + 1) * FRAME_S, 1),
                       "track_ids": sorted(int(t) for t in np.unique(track_id[members]))})
    return events


def incident_windows(crashes: list[dict], gridlocks: list[dict], n_frames: int, config: HighwayConfig) -> list[dict]:
    """Merged frame windows ``{"start_frame", "end_frame", "reasons"}`` (inclusive, clipped to 1..n_frames)."""
    margin = int(round(config.window_margin_s / FRAME_S))
    spans = [(c["frame_id"], c["frame_id"], "crash") for c in crashes]
    spans += [(g["start_frame"], g["end_frame"], "gridlock") for g in gridlocks]
    windows: list[dict] = []
    for start, end, reason in sorted(spans):
        lo, hi = max(1, start - margin), min(n_frames, end + margin)
        if windows and lo <= windows[-1]["end_frame"] + 1:
            windows[-1]["end_frame"] = max(windows[-1]["end_frame"], hi)
            if reason not in windows[-1]["reasons"]:
                windows[-1]["reasons"].append(reason)
        else:
            windows.append({"start_frame": lo, "end_frame": hi, "reasons": [reason]})
    return windows


def frames_outside(frame_id: np.ndarray, windows: list[dict]) -> np.ndarray:
    """``(R,)`` True for rows whose frame lies in none of ``windows``."""
    keep = np.ones(frame_id.shape, bool)
    for w in windows:
        keep &= (frame_id < w["start_frame"]) | (frame_id > w["end_frame"])
    return keep


def write_tracks(root: str | Path, scenario: str, rec: EpisodeRecording, file_number: int,
                 file_digits: int = 3) -> Path:
    """Write ``rec`` as ``vehicle_tracks_{file_number}.csv`` (INTERACTION v1.2 columns; mm, mm/s and mrad
    resolution, lengths and widths in cm, as the dataset) with the project's one track writer; psi is the body
    heading. Returns the file."""
    tracks, column = np.unique(rec.track_id, return_inverse=True)
    step = rec.frame_id - 1
    shape = (rec.n_frames, tracks.size)
    states = np.zeros(shape + (4,))
    states[step, column] = np.column_stack([rec.x, rec.y, rec.vx, rec.vy])
    psi = np.zeros(shape)
    psi[step, column] = rec.psi
    present = np.zeros(shape, bool)
    present[step, column] = True
    _, first = np.unique(column, return_index=True)
    return export_rollout(root, scenario, states, present, tracks.tolist(), rec.length[first], rec.width[first],
                          np.full(tracks.size, AGENT_TYPE_VEHICLE), psi=psi, file_number=file_number,
                          file_digits=file_digits, decimals=3, size_decimals=2)[0]


def scenario_dir(root: str | Path, scenario: str) -> Path:
    return Path(root) / "recorded_trackfiles" / scenario


def plot_recording(path: Path, first: EpisodeRecording, results: list[dict], vehicles_per_frame: list[np.ndarray]) -> None:
    """PNG: the first episode's paths with its crashes, and vehicles on the road per episode with its windows."""
    fig, (ax_map, ax_count) = new_figure(1, 2, figsize=(12, 5.5))
    bounds = np.flatnonzero(np.diff(first.track_id)) + 1
    for start, stop in zip(np.r_[0, bounds], np.r_[bounds, first.track_id.size]):
        ax_map.plot(first.x[start:stop], first.y[start:stop], lw=0.8, color="0.55")
    for crash in results[0]["crashes"]:
        at = (first.frame_id == crash["frame_id"]) & np.isin(first.track_id, crash["track_ids"])
        ax_map.plot(first.x[at], first.y[at], "rx", ms=9, mew=2)
    ax_map.set(aspect="equal", xlabel="x [m]", ylabel="y [m]",
               title=f"{results[0]['file']}: {results[0]['vehicles']} vehicles, {len(results[0]['crashes'])} crashes (x)")
    for result, counts in zip(results, vehicles_per_frame):
        line, = ax_count.plot(np.arange(1, counts.size + 1) * FRAME_S, counts, lw=1, label=result["file"])
        for window in result["windows"]:
            ax_count.axvspan(window["start_frame"] * FRAME_S, window["end_frame"] * FRAME_S, color=line.get_color(),
                             alpha=0.15)
    ax_count.set(xlabel="time [s]", ylabel="vehicles on the road",
                 title="vehicles per frame (shaded: crash/gridlock windows)")
    if len(results) <= 10:
        ax_count.legend(fontsize=7)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    atomic_write_bytes(path, buffer.getvalue())


def record_dataset(root: str | Path, episodes: int, seed: int, config: HighwayConfig = HighwayConfig(),
                   progress: bool = True, overwrite: bool = False) -> dict:
    """Record ``episodes`` episodes into ``ROOT/recorded_trackfiles/<scenario>/`` and return the summary.

    Refuses a scenario directory that already holds track files (nothing is overwritten). The summary (also
    written to ``highway_summary.json``) holds the config, seeds, highway-env version and per episode: file,
    seed, vehicles, frames, rows, ego_track_id, crashes, gridlocks, windows, dropped_rows, wall_s.
    """
    from importlib.metadata import version

    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    config.validate()
    out_dir = scenario_dir(root, config.scenario)
    existing = sorted(out_dir.glob("*_tracks_*.csv")) if out_dir.is_dir() else []
    if (existing or (out_dir / SUMMARY_NAME).exists()) and not overwrite:
        raise ValueError(f"{out_dir} already holds a recording ({existing[0].name if existing else SUMMARY_NAME}); "
                         "choose another --out or scenario")
    for stale in existing:  # overwrite: a shorter recording must not leave the old one's extra files behind
        stale.unlink()
    env = make_env(config)
    seeds = episode_seeds(seed, episodes)
    width = max(3, len(str(episodes - 1)))
    results: list[dict] = []
    vehicles_per_frame: list[np.ndarray] = []
    first: EpisodeRecording | None = None
    bar = progress_bar(total=episodes * config.n_frames, unit="frame", desc="highway", disable=not progress)
    try:
        for episode, episode_seed in enumerate(seeds):
            bar.set_postfix(episode=f"{episode + 1}/{episodes}")
            started = time.perf_counter()
            rec = record_episode(env, episode_seed, config, on_frame=lambda: bar.update(1))
            first = rec if first is None else first
            vehicles_per_frame.append(np.bincount(rec.frame_id, minlength=rec.n_frames + 1)[1:])
            crashes = detect_crashes(rec.track_id, rec.frame_id, rec.crashed, rec.x, rec.y)
            gridlocks = detect_gridlocks(rec.track_id, rec.frame_id, rec.x, rec.y, rec.vx, rec.vy, rec.n_frames, config)
            windows = incident_windows(crashes, gridlocks, rec.n_frames, config)
            written = rec.select(frames_outside(rec.frame_id, windows)) if config.drop_incidents else rec
            name = write_tracks(root, config.scenario, written, episode, width).name
            results.append({
                "file": name, "episode": episode, "seed": episode_seed,
                "vehicles": int(np.unique(rec.track_id).size), "frames": rec.n_frames, "rows": int(rec.track_id.size),
                "rows_written": int(written.track_id.size), "dropped_rows": int(rec.track_id.size - written.track_id.size),
                "ego_track_id": rec.ego_track_id, "crashes": crashes, "gridlocks": gridlocks, "windows": windows,
                "wall_s": round(time.perf_counter() - started, 3),
            })
    finally:
        bar.close()
        env.close()
    summary = {
        "source": {"package": "highway-env", "version": version("highway-env"), "env_id": ENV_ID,
                   "simulation_hz": SIMULATION_HZ, "policy_hz": SIMULATION_HZ,
                   "spawn_probability_per_frame": config.spawn_rate_per_s * FRAME_S},
        "seed": seed, "episodes": episodes, "config": dataclasses.asdict(config), "frame_ms": FRAME_MS,
        "totals": {
            "vehicles": sum(r["vehicles"] for r in results), "rows": sum(r["rows"] for r in results),
            "rows_written": sum(r["rows_written"] for r in results),
            "crashes": sum(len(r["crashes"]) for r in results), "gridlocks": sum(len(r["gridlocks"]) for r in results),
            "wall_s": round(sum(r["wall_s"] for r in results), 3),
        },
        "files": results,
    }
    plot_recording(out_dir / PLOT_NAME, first, results, vehicles_per_frame)
    atomic_write_bytes(out_dir / SUMMARY_NAME, (json.dumps(summary, indent=2) + "\n").encode())
    return summary
