"""The oracle (``training.oracle.fit``): it recovers a known gamma through a binding row, the gain-only fit is the
closed form, and ``resp eval oracle`` writes the contracted ``oracle.json`` on a fixture cache."""

import json

import numpy as np
import pytest

from resp_env.filter import FilterParams, batched_filter
from resp_env.cbf import CBFParams
from resp_env.cbf_kinds import gain_of, with_gain
from training.oracle.fit import ORACLE_CBF, OracleConfig, fit_gamma, gain_only_closed_form, oracle_filter, parse_cbf

LOG_RANGE = (np.log(1e-4), np.log(1e4))
DISTANCE_4 = with_gain(CBFParams(kind="distance", margin=ORACLE_CBF.margin), 4.0)  # the CLI test's --cbf distance@4


def _head_on(n_scenes: int = 3):
    """Two agents 5 m apart closing at 4 m/s on x and pushing towards each other (the distance@4 row binds, within
    the box), u_des with a free y component so the shrink of each agent is visible too."""
    states = np.zeros((n_scenes, 2, 4), np.float32)
    states[:, 0] = [0.0, 0.0, 2.0, 0.0]
    states[:, 1] = [5.0, 0.0, -2.0, 0.0]
    states[:, 1, 1] = np.linspace(0.0, 0.4, n_scenes)
    u_des = np.tile(np.array([[3.5, 0.8], [-3.5, -0.6]], np.float32), (n_scenes, 1, 1))
    return states, u_des, np.ones((n_scenes, 2), bool), np.full((n_scenes, 2), 0.9, np.float32)


@pytest.mark.slow  # issue 33: the default suite's budget
def test_fit_recovers_a_known_gamma_through_a_binding_row():
    params = OracleConfig(filter=oracle_filter(DISTANCE_4)).filter_params()  # the CLI test's: one compile
    states, u_des, present, radii = _head_on()
    gamma_true = np.tile(np.array([1.0, 3.0], np.float32), (len(states), 1))
    truth = batched_filter(u_des, states, gamma_true, present, radii, params)
    assert np.asarray(truth.diagnostics.active_pairs).all()  # the row binds in every scene
    starts = np.stack([np.zeros_like(gamma_true), np.full_like(gamma_true, 2.0)])
    # 0.2: the CLI's default rate, so both tests share one compile.
    fit = fit_gamma(u_des, states, np.asarray(truth.u), present, radii, params, LOG_RANGE, starts, 300, 0.2)
    np.testing.assert_allclose(fit.log_gamma, np.log(gamma_true), atol=0.1)  # float32 solves
    np.testing.assert_allclose(fit.u, truth.u, atol=5e-3)
    assert fit.active.all() and fit.final.min(0).max() < 1e-4 < fit.history[0].max()
    assert fit.final.shape == (2, len(states)) and fit.starts_log_gamma.shape == (2,) + gamma_true.shape


def test_gain_only_fit_equals_the_closed_form():
    rng = np.random.default_rng(0)
    n = 12
    u_des = rng.normal(0, 1.0, (n, 1, 2)).astype(np.float32)
    shrink = rng.uniform(0.05, 0.95, (n, 1, 1))
    u_rec = (shrink * u_des + rng.normal(0, 0.05, (n, 1, 2))).astype(np.float32)
    states = np.zeros((n, 1, 4), np.float32)
    present = np.ones((n, 1), bool)
    radii = np.ones((n, 1), np.float32)
    params = FilterParams()
    starts = np.stack([np.zeros((n, 1)), np.full((n, 1), -3.0)]).astype(np.float32)
    fit = fit_gamma(u_des, states, u_rec, present, radii, params, LOG_RANGE, starts, 400, 0.1)
    closed = gain_only_closed_form(u_des, u_rec, params.beta1, LOG_RANGE)
    s = np.exp(closed) / (np.exp(closed) + params.beta1)
    interior = s < 0.9  # where the shrink is not flat in log gamma
    assert interior.sum() >= 6
    np.testing.assert_allclose(fit.log_gamma[interior], closed[interior], atol=0.02)
    np.testing.assert_allclose(fit.u, s[..., None] * u_des, atol=2e-3)


def test_config_and_cbf_parsing():
    assert parse_cbf("distance@4") == ("distance", 4.0) and parse_cbf("horizon@1") == ("collision_cone_horizon", 1.0)
    with pytest.raises(ValueError, match="unknown CBF kind"):
        parse_cbf("cones@1")
    assert parse_cbf("distance") == ("distance", 1.0)
    for bad in ("distance@-1", "distance@0", "distance@nan", "distance@inf", "distance@x"):
        with pytest.raises(ValueError, match="--cbf .*positive number"):
            parse_cbf(bad)
    # One KIND@GAIN parser (resp_env.names.parse_kind_gain) for --cbf and --families: the same spellings.
    from training.data.constraint_stats import parse_families

    assert parse_families("cone@2, horizon@0.5") == (("collision_cone", 2.0), ("collision_cone_horizon", 0.5))
    for bad in ("distance", "distance@-4", "cones@1"):
        with pytest.raises(ValueError, match="--families"):
            parse_families(bad)
    with pytest.raises(ValueError, match="objective"):
        oracle_filter(objective="gain")
    only = OracleConfig(filter=oracle_filter(DISTANCE_4, "constraint_only"))
    # Constraint-only: no shrink wherever no row binds (u = clip(u_des) within 1e-3 at the smallest gamma).
    g = np.exp(only.log_gamma_range[0])
    params = only.filter_params()
    assert params.objective == only.objective == "constraint_only"
    assert params.gamma_floor <= g and g / (g + params.beta1) > 0.999 and params.cbf.a1 == 4.0
    # The config saves the whole filter spec; a config.json of the previous version (flat fields) still loads.
    assert OracleConfig.from_json(only.to_json()) == only
    legacy = {k: v for k, v in only.to_json().items() if k != "filter"} | {
        "cbf_kind": "distance", "cbf_gain": 4.0, "cbf_margin": 0.05, "horizon_s": 3.0, "objective": "constraint_only"}
    assert OracleConfig.from_json(legacy) == only
    assert OracleConfig.from_json({"cbf_kind": "collision_cone_horizon", "cbf_gain": 1.0}) == OracleConfig()


def _crossing(t, point, t_pass, speed, heading_deg):
    d = np.array([np.cos(np.radians(heading_deg)), np.sin(np.radians(heading_deg))])
    pos = point + speed * (t - t_pass)[:, None] * d
    return np.concatenate([pos, np.broadcast_to(speed * d, pos.shape)], -1)


def test_cli_oracle_end_to_end_on_a_fixture_cache(tmp_path, capsys):
    from conftest import assert_pngs
    from training.cli import main
    from training.data.export import export_rollout

    t = np.arange(90) * 0.1
    states = np.stack([_crossing(t, np.zeros(2), 3.0, 5.0, 0.0), _crossing(t, np.zeros(2), 6.0, 2.5, 90.0),
                       _crossing(t, np.array([0.0, 30.0]), 4.0, 5.0, 180.0)], 1)
    export_rollout(tmp_path / "data", "s", states, np.ones((90, 3), bool), [1, 2, 3], np.full(3, 4.5),
                   np.full(3, 1.8), np.zeros(3, int))
    cache = tmp_path / "cache.npz"
    assert main(["data", "interaction", "--root", str(tmp_path / "data"), "--scenario", "s", "--out", str(cache),
                 "--history", "3", "--horizon", "2", "--block-frames", "30", "--n-max", "2"]) == 0
    capsys.readouterr()
    assert main(["data", "conflicts", str(cache), "--split", "all", "-n", "1"]) == 0
    assert "PET" in capsys.readouterr().out
    out = tmp_path / "oracle"
    assert main(["eval", "oracle", "--data", str(cache), "--split", "all", "--max-scenes", "6", "--steps", "25",
                 "--no-float64", "--cbf", "distance@4", "--out", str(out)]) == 0
    report = json.loads((out / "oracle.json").read_text())
    assert set(report["explained_vs_desired"]) >= {"all", "binding"}
    assert set(report["explained_vs_gain_only"]) >= {"all", "binding"}
    assert set(report["binding_fraction"]) >= {"scenes", "conflict_pairs"}
    assert {"1", "2", "4", "window_1_4"} <= set(report["yield"])
    for entry in (report["yield"]["4"], report["yield"]["window_1_4"]):
        assert {"n_pairs", "auc_oracle", "auc_cv_arrival"} <= set(entry)
    assert report["yield"]["1"]["n_pairs"] >= 1  # 2 yields to 1 at the origin
    assert 0 <= report["yield_binding_pairs"]["n_pairs"] <= sum(report["yield"][k]["n_pairs"] for k in "1234")
    assert {"loss_change_last_steps", "start_loss_gap_median", "fallbacks"} <= set(report["convergence"])
    assert report["n_scenes"]["random"] == 6 and report["explained_vs_desired"]["all"] is not None
    config = json.loads((out / "config.json").read_text())
    assert config["seed"] == 0 and config["filter"]["cbf"]["kind"] == "distance"
    assert OracleConfig.from_json(config).filter == oracle_filter(DISTANCE_4)  # the whole spec, CBF included
    assert "| linear_feedback | distance@4 | paper |" in (out / "oracle.md").read_text()
    assert_pngs(out, ["oracle.png"])
    assert main(["eval", "oracle", "--data", str(cache), "--cbf", "cone@x", "--out", str(tmp_path / "o2")]) == 2


def test_row_calibration_keeps_rows_the_recorded_controls_satisfy():
    from types import SimpleNamespace

    from training.oracle.calibrate import Calibration, calibrate

    # Two agents 4 m apart at rest: a 0.5 m margin is satisfied, a 10 m margin (discs overlapping) is violated.
    states = np.zeros((4, 2, 4), np.float32)
    states[:, 1, 0] = 4.0
    samples = SimpleNamespace(states=states, radii=np.full((4, 2), 0.9, np.float32), present=np.ones((4, 2), bool),
                              u=np.zeros((4, 2, 2), np.float32))
    grid = (("distance", 1.0, 10.0, 3.0, 1.0), ("distance", 1.0, 0.5, 3.0, 1.0))
    best, table = calibrate(samples, grid=grid)
    assert table[0]["violated"] == 1.0 and table[1]["violated"] == 0.0
    assert (best.cbf.kind, best.cbf.margin, gain_of(best.cbf)) == ("distance", 0.5, 1.0)
    assert Calibration.from_json(best.to_json()) == best
    flat = {"kind": "distance", "gain": 1.0, "margin": 0.5, "horizon_s": 3.0, "radius_scale": 1.0,
            "violated": best.violated, "near": best.near}  # calibration.json's "chosen" of the previous version
    assert Calibration.from_json(flat) == best
    with pytest.raises(ValueError, match="no CBF candidate"):
        calibrate(samples, grid=grid[:1])
