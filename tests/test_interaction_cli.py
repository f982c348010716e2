"""`resp data interaction` and `resp data stats` end to end on an exported fixture."""

import json

import numpy as np
import pytest

from conftest import assert_pngs
from training.cli import main
from training.data.cache import read_metadata
from training.data.export import export_rollout


# Slow marker (issue 33): the data pipeline end to end compiles the constraint statistics of two CBF kinds
# (about 90 s); assertions unchanged.
@pytest.mark.slow
def test_cli_builds_a_cache_and_plots_its_stats(tmp_path, capsys):
    n_steps = 70
    t = np.arange(n_steps)[:, None]
    states = np.zeros((n_steps, 3, 4))
    states[..., 2] = np.array([4.0, -3.0, 1.0]) + 0.05 * t  # gently accelerating along x, 6 m apart in y
    states[..., 0] = np.cumsum(states[..., 2], axis=0) * 0.1
    states[..., 1] = np.array([0.0, 6.0, 12.0])
    present = np.ones((n_steps, 3), bool)
    present[:3, 1] = False
    present[5, 2] = False
    export_rollout(tmp_path / "data", "s", states, present, [1, 2, 3], np.full(3, 4.5), np.full(3, 1.8),
                   np.array([0, 0, 1]))
    out = tmp_path / "cache.npz"
    code = main(["data", "interaction", "--root", str(tmp_path / "data"), "--scenario", "s", "--out", str(out),
                 "--desired", "constant_acceleration", "--history", "5", "--horizon", "5", "--block-frames", "12"])
    assert code == 0
    text = capsys.readouterr().out
    meta = read_metadata(out)
    assert meta["desired"]["policy"] == "constant_acceleration" and meta["config"]["history"] == 5
    assert meta["rows_read"] == present.sum() and meta["read"]["gaps"] == 1
    assert f"scenes: {meta['scenes']['total']} (train {meta['split']['n_train']}" in text
    assert main(["data", "stats", str(out), "--plots", str(tmp_path / "plots"), "--activity-split", "train",
                 "--families", "distance@4,collision_cone@1", "--geometry", "discs2"]) == 0
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == ["acceleration.png", "agents_per_frame.png", "scenes.csv", "speed.png", "stats.json"]
    assert_pngs(tmp_path / "plots", ["acceleration.png", "agents_per_frame.png", "speed.png"])
    scenes = (tmp_path / "plots" / "scenes.csv").read_text().splitlines()
    assert scenes[0] == "scene,split,agent_ids" and len(scenes) == 1 + meta["scenes"]["total"]
    printed = capsys.readouterr().out
    assert "agent ids" in printed
    stats = json.loads((tmp_path / "plots" / "stats.json").read_text())
    assert abs(stats["accel_longitudinal"]["p50"] - 0.5) < 1e-3  # dv = 0.05 per 0.1 s
    activity = stats["constraint_activity"]
    # Parallel lanes 6 m apart: the distance HOCBF never binds; every share is a fraction of counted pairs.
    for key in ("distance@4", "collision_cone@1"):
        entry = activity[key]
        assert entry["pairs"] > 0 and 0.0 <= entry["scene_violation"] <= 1.0 and 0.0 <= entry["changed_controls"] <= 1.0
    assert activity["distance@4"]["pair_violation"] == 0.0 and activity["distance@4"]["changed_controls"] == 0.0
    assert all(activity[key]["unconverged_scenes"] == 0 for key in ("distance@4", "collision_cone@1"))
    # The whole filter spec is recorded, and reads back.
    from training.data.constraint_stats import ActivityConfig

    config = ActivityConfig.from_json(activity["config"])
    assert config.filter.cbf.margin == 0.0 and config.geometry == "discs2"
    assert config.families == (("distance", 4.0), ("collision_cone", 1.0))
    assert ActivityConfig.from_json({"margin": 0.0, "horizon_s": 2.0}).filter.cbf.horizon_s == 2.0  # earlier versions
    assert "| collision_cone | 1 |" in printed
    # One KIND@GAIN parser (resp_env.names.parse_kind_gain) for --families and --cbf: the cone abbreviations are
    # accepted by both; an unknown kind or a family without its gain is refused with exit code 2.
    from training.data.constraint_stats import parse_families

    assert parse_families("cone@1,horizon@2") == (("collision_cone", 1.0), ("collision_cone_horizon", 2.0))
    assert main(["data", "stats", str(out), "--families", "potential@1"]) == 2
    assert main(["data", "stats", str(out), "--families", "distance"]) == 2


def test_cli_reports_bad_input_without_traceback(tmp_path, capsys):
    bad = tmp_path / "recorded_trackfiles" / "s" / "vehicle_tracks_000.csv"
    bad.parent.mkdir(parents=True)
    bad.write_text("track_id,frame_id,timestamp_ms,x,y,vx,vy,psi_rad,length\n")
    assert main(["data", "interaction", "--root", str(tmp_path), "--scenario", "s", "--out", str(tmp_path / "c.npz")]) == 2
    assert "vehicle_tracks_000.csv:1: missing column(s) width" in capsys.readouterr().err
    assert not (tmp_path / "c.npz").exists()
