"""Trajectory metrics against hand-computed cases."""

import numpy as np
import pytest

from training.metrics import mean_and_se, trajectory_metrics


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
