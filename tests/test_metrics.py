"""Trajectory metrics against hand-computed cases."""

import numpy as np
import pytest

from training.transformer.metrics import mean_and_se, trajectory_metrics


def _case():
    # 1 scene, 2 agents, 3 steps. Ground truth: both at rest at (0,0) and (10,0).
    future = np.zeros((1, 3, 2, 2))
    future[:, :, 1, 0] = 10.0
    mask = np.ones((1, 3, 2), bool)
    present = np.ones((1, 2), bool)
    radii = np.full((1, 2), 0.5)
    start = future[:, 0]
    # Two samples. Sample 0: agent 0 errors 0.5, 1.0, 1.5 along x; agent 1 exact.
    # Sample 1: agent 0 exact; agent 1 errors 0, 0, 2 along y.
    pred = np.repeat(future[:, None], 2, axis=1).copy()
    pred[0, 0, :, 0, 0] += [0.5, 1.0, 1.5]
    pred[0, 1, :, 1, 1] += [0.0, 0.0, 2.0]
    return pred, future, mask, present, radii, start


def test_mean_over_samples_hand_computed():
    pred, future, mask, present, radii, start = _case()
    m = trajectory_metrics(pred, future, mask, present, radii, start, horizon=3, reduction="mean")
    # Per-agent ADE averaged over samples: agent 0 (1.0 + 0)/2 = 0.5, agent 1 (0 + 2/3)/2 = 1/3.
    assert m.ade == pytest.approx((0.5 + 1 / 3) / 2)
    # Misses (max error > 1): agent 0 in sample 0 (1.5), agent 1 in sample 1 (2.0) -> each 0.5.
    assert m.miss_rate == pytest.approx(0.5)
    assert m.miss_rate_se == pytest.approx(0.0)
    assert m.ade_se == pytest.approx(np.std([0.5, 1 / 3], ddof=1) / np.sqrt(2))
    assert m.collision_rate == 0.0 and m.n_units == 2 and m.k == 1


def test_best_of_k_and_horizon_and_mask():
    pred, future, mask, present, radii, start = _case()
    best = trajectory_metrics(pred, future, mask, present, radii, start, horizon=3, reduction="best")
    assert best.ade == 0.0 and best.miss_rate == 0.0 and best.k == 2
    short = trajectory_metrics(pred, future, mask, present, radii, start, horizon=2, reduction="mean")
    # Over 2 steps: agent 0 sample 0 errors (0.5, 1.0): ADE 0.75, max 1.0 is not > 1 -> no miss.
    assert short.ade == pytest.approx((0.75 / 2 + 0.0) / 2)
    assert short.miss_rate == 0.0
    # An unobserved last step is ignored: agent 1's 2 m error disappears.
    mask[0, 2, 1] = False
    masked = trajectory_metrics(pred, future, mask, present, radii, start, horizon=3, reduction="mean")
    assert masked.miss_rate == pytest.approx(0.25)
    # An absent agent is not a unit.
    present[0, 1] = False
    assert trajectory_metrics(pred, future, mask, present, radii, start, 3).n_units == 1


def test_collision_rate_counts_new_overlaps_only():
    pred, future, mask, present, radii, start = _case()
    pred = pred[:, :1].copy()
    pred[0, 0, 2, 1] = [0.6, 0.0]  # agent 1 jumps next to agent 0 at the last step (distance 0.6 < 1.0)
    m = trajectory_metrics(pred, future, mask, present, radii, start, horizon=3)
    assert m.collision_rate == 1.0
    assert trajectory_metrics(pred, future, mask, present, radii, start, horizon=2).collision_rate == 0.0
    start_overlap = start.copy()
    start_overlap[0, 1] = [0.5, 0.0]  # already overlapping at T: not a predicted collision
    assert trajectory_metrics(pred, future, mask, present, radii, start_overlap, horizon=3).collision_rate == 0.0


def test_bad_inputs_and_se_edge_cases():
    pred, future, mask, present, radii, start = _case()
    with pytest.raises(ValueError, match="horizon"):
        trajectory_metrics(pred, future, mask, present, radii, start, horizon=4)
    with pytest.raises(ValueError, match="reduction"):
        trajectory_metrics(pred, future, mask, present, radii, start, horizon=3, reduction="median")
    with pytest.raises(ValueError, match="S, K, H, N, 2"):
        trajectory_metrics(pred[0], future, mask, present, radii, start, horizon=3)
    assert mean_and_se(np.array([2.0])) == (2.0, 0.0)
    assert all(np.isnan(mean_and_se(np.array([]))))


def test_results_csv_columns_and_markdown(tmp_path):
    from training.transformer.evaluate import CSV_COLUMNS, read_results, write_results

    row = dict(method="responsibility", activation="none", desired="constant_acceleration", horizon_s=1.0, ade=0.1,
               ade_se=0.01, miss_rate=0.02, miss_rate_se=0.005, collision_rate=0.0, k=4)
    write_results([row, dict(row, method="constant_velocity", activation="", desired="", k=1),
                   dict(row, run="cp_run", cbf_kind="conflict_point")], tmp_path)
    header = (tmp_path / "results.csv").read_text().splitlines()[0]
    assert header == "method,activation,desired,horizon_s,ade,ade_se,miss_rate,miss_rate_se,collision_rate,k,run,cbf_kind"
    assert tuple(header.split(",")) == CSV_COLUMNS
    rows = read_results(tmp_path / "results.csv")
    assert rows[0]["method"] == "responsibility" and float(rows[0]["miss_rate"]) == 0.02 and rows[1]["k"] == "1"
    md = (tmp_path / "results.md").read_text()
    assert "| responsibility, none (u_des: constant_acceleration) | 4 | 0.100" in md and "2.00 ± 0.50" in md
    # Several runs evaluated together: each model row names its run and constraint kind.
    assert rows[2]["run"] == "cp_run" and rows[2]["cbf_kind"] == "conflict_point" and rows[0]["run"] == ""
    assert "| responsibility, none (u_des: constant_acceleration) [cp_run, conflict_point] | 4 |" in md


def test_gamma_density_plot_picks_interacting_agents(tmp_path):
    import jax

    from training.transformer.plots import interacting_agents, plot_gamma_density
    from training.transformer.train import synthetic_scene_samples

    # 4 agents on a line at x = 0, 30, 60, 62.5 (radius 1): only agents 2 and 3 come close.
    positions = np.zeros((5, 6, 4, 2))
    positions[..., 0] = np.array([0.0, 30.0, 60.0, 62.5])
    radii = np.ones(4)
    assert interacting_agents(positions, np.ones(4, bool), radii, count=2) == [2, 3]
    assert interacting_agents(positions, np.array([True, False, False, False]), radii) == [0]
    sample = jax.tree_util.tree_map(lambda x: x[0], synthetic_scene_samples(0, 1, n_agents=4, history=4, horizon=6))
    gammas = np.random.default_rng(0).normal(size=(5, 6, 4))
    path = plot_gamma_density(sample, positions, gammas, tmp_path / "g.png", title="t")
    assert path.exists() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
