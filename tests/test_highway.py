"""highway-env intersection traffic recorded into the INTERACTION layout (training.data.highway)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from training.cli import main
from training.data.highway import (
    CSV_HEADER,
    SUMMARY_NAME,
    HighwayConfig,
    detect_crashes,
    detect_gridlocks,
    frames_outside,
    incident_windows,
    record_dataset,
    scenario_dir,
)
from training.data.interaction import read_scenario

SEED = 10  # its first episode has two crashes within 4 s (frames 20 and 36), so the drop path is exercised
SHORT = HighwayConfig(duration_s=10.0)


def _tracks_bytes(root) -> bytes:
    return (scenario_dir(root, SHORT.scenario) / "vehicle_tracks_000.csv").read_bytes()


def _without_timing(summary: dict) -> dict:
    summary = json.loads(json.dumps(summary))
    summary["totals"].pop("wall_s")
    for f in summary["files"]:
        f.pop("wall_s")
    return summary


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("highway")
    summary = record_dataset(root, 1, SEED, SHORT, progress=False)
    return root, summary


def test_recording_is_byte_identical_for_a_seed(recorded, tmp_path):
    root, summary = recorded
    again = record_dataset(tmp_path / "again", 1, SEED, SHORT, progress=False)
    assert _tracks_bytes(tmp_path / "again") == _tracks_bytes(root)
    assert _without_timing(again) == _without_timing(summary)
    other = record_dataset(tmp_path / "other", 1, SEED + 1, SHORT, progress=False)
    assert _tracks_bytes(tmp_path / "other") != _tracks_bytes(root)
    assert other["files"][0]["seed"] != summary["files"][0]["seed"]


def test_recording_loads_through_the_interaction_reader(recorded):
    root, summary = recorded
    text = _tracks_bytes(root).decode()
    assert text.splitlines()[0] == CSV_HEADER
    table, read = read_scenario(root, SHORT.scenario)
    episode = summary["files"][0]
    assert read.rows_read == episode["rows"] == table.frame.size
    assert read.skipped == {} and read.gaps == 0  # every vehicle is seen in every frame from arrival to departure
    assert dict(read.agent_types) == {"car": episode["rows"]}
    assert table.track_id.size == episode["vehicles"] and str(episode["ego_track_id"]) in set(table.track_id)
    assert table.frame.min() == 1 and table.frame.max() == SHORT.n_frames
    # the recorded velocity is the realised one (slip included): p[k+1] = p[k] + 0.1 v[k], to the file's mm rounding,
    # except across a collision (highway-env's impact offset) and its aftermath
    crashed_tracks = {str(t) for c in episode["crashes"] for t in c["track_ids"]}
    clean = ~np.isin(table.track_id[table.track], sorted(crashed_tracks))
    step = (table.track[1:] == table.track[:-1]) & clean[1:]
    error = np.hypot(np.diff(table.x) / 0.1 - table.vx[:-1], np.diff(table.y) / 0.1 - table.vy[:-1])[step]
    assert step.sum() > 400 and error.max() < 0.02
    assert np.all(np.abs(table.psi) <= np.pi + 5e-4) and np.allclose(table.length, 5.0) and np.allclose(table.width, 2.0)


def test_drop_incidents_removes_the_windows_and_still_loads(recorded, tmp_path):
    root, summary = recorded
    episode = summary["files"][0]
    assert [c["frame_id"] for c in episode["crashes"]] == [20, 36]
    assert episode["windows"] == [{"start_frame": 1, "end_frame": 66, "reasons": ["crash"]}]
    dropped = record_dataset(tmp_path, 1, SEED, HighwayConfig(duration_s=10.0, drop_incidents=True), progress=False)
    kept = dropped["files"][0]
    assert kept["crashes"] == episode["crashes"] and kept["dropped_rows"] > 0
    table, _ = read_scenario(tmp_path, SHORT.scenario)
    assert table.frame.size == kept["rows_written"] == episode["rows"] - kept["dropped_rows"]
    assert table.frame.min() == 67
    full, _ = read_scenario(root, SHORT.scenario)
    assert table.frame.size == int((full.frame >= 67).sum())
    on_disk = json.loads((scenario_dir(tmp_path, SHORT.scenario) / SUMMARY_NAME).read_text())
    assert on_disk["config"]["drop_incidents"] is True and on_disk["seed"] == SEED


def test_crashes_hand_made():
    # tracks 1 and 2 collide at frame 5; track 3 hits wreck 2 at frame 8; tracks 4 and 5 collide far away at frame 5
    frames = np.arange(1, 11)
    rows = {1: (0.0, 5), 2: (4.0, 5), 3: (9.0, 8), 4: (100.0, 5), 5: (104.0, 5), 6: (50.0, None)}
    track_id, frame_id, crashed, x = [], [], [], []
    for track, (position, onset) in rows.items():
        track_id += [track] * frames.size
        frame_id += list(frames)
        crashed += [onset is not None and f >= onset for f in frames]
        x += [position] * frames.size
    track_id, frame_id, crashed, x = map(np.asarray, (track_id, frame_id, crashed, x))
    events = detect_crashes(track_id, frame_id, crashed, x, np.zeros_like(x))
    assert events == [
        {"frame_id": 5, "timestamp_ms": 500, "track_ids": [1, 2]},
        {"frame_id": 5, "timestamp_ms": 500, "track_ids": [4, 5]},
        {"frame_id": 8, "timestamp_ms": 800, "track_ids": [2, 3]},
    ]


def test_gridlock_hand_made_and_windows():
    config = HighwayConfig()  # 0.5 m/s, 5 s, 20 m core, 3 s margins
    n = 200
    frames = np.arange(1, n + 1)
    # track 1 waits in the core, frames 11-80 stopped (7 s), then drives off; track 2 stopped in the core
    # frames 101-140 only (4 s, too short); track 3 drives far outside the core all the time
    speed1 = np.where((frames >= 11) & (frames <= 80), 0.1, 5.0)
    speed2 = np.where((frames >= 101) & (frames <= 140), 0.0, 5.0)
    in_core1 = frames <= 150
    track_id = np.r_[np.full(n, 1), np.full(n, 2), np.full(n, 3)]
    frame_id = np.r_[frames, frames, frames]
    x = np.r_[np.where(in_core1, 10.0, 60.0), np.where(frames >= 101, 5.0, 80.0), np.full(n, 50.0)]
    vx = np.r_[speed1, speed2, np.full(n, 8.0)]
    gridlocks = detect_gridlocks(track_id, frame_id, x, np.zeros_like(x), vx, np.zeros_like(vx), n, config)
    # frames 1-10 track 1 moves in the core; 11-80 stuck; track 2 enters the core at 101 while track 1 is already out
    assert gridlocks == [{"start_frame": 11, "end_frame": 80, "duration_s": 7.0, "track_ids": [1]}]
    crashes = [{"frame_id": 100, "timestamp_ms": 10000, "track_ids": [2, 3]}, {"frame_id": 195, "timestamp_ms": 19500,
                                                                            "track_ids": [1, 3]}]
    windows = incident_windows(crashes, gridlocks, n, config)
    assert windows == [{"start_frame": 1, "end_frame": 130, "reasons": ["gridlock", "crash"]},
                       {"start_frame": 165, "end_frame": 200, "reasons": ["crash"]}]
    keep = frames_outside(frame_id, windows)
    assert set(frame_id[keep]) == set(range(131, 165))


def test_cli_records_and_refuses_to_overwrite(tmp_path, capsys):
    args = ["data", "highway", "--episodes", "2", "--seed", "3", "--out", str(tmp_path), "--duration", "0.5",
            "--quiet"]
    assert main(args) == 0
    out_dir = scenario_dir(tmp_path, SHORT.scenario)
    assert sorted(p.name for p in out_dir.iterdir()) == [
        "highway_summary.json", "highway_summary.png", "vehicle_tracks_000.csv", "vehicle_tracks_001.csv"]
    summary = json.loads((out_dir / SUMMARY_NAME).read_text())
    assert summary["episodes"] == 2 and [f["frames"] for f in summary["files"]] == [5, 5]
    before = (out_dir / "vehicle_tracks_000.csv").read_bytes()
    assert main(args) == 2 and "already holds" in capsys.readouterr().err
    assert (out_dir / "vehicle_tracks_000.csv").read_bytes() == before
    assert main(["data", "highway", "--episodes", "1", "--out", str(tmp_path / "x"), "--duration", "0.01"]) == 2
    assert "duration must be at least" in capsys.readouterr().err
