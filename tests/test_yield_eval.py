"""The yield test: conflict detection on written tracks (crossing, following, side by side), AUCs and the
gamma spread decomposition."""

import numpy as np

from training.data.export import export_rollout
from training.data.interaction import read_scenario
from training.data.scenes import SceneConfig, build_scene_set
from training.data.split import SplitConfig
from training.yield_eval import auc, cv_arrival, find_conflicts, gamma_spread


def _tracks(tmp_path):
    """Agent 0 drives east through the origin at t = 3 s; agent 1 drives north and reaches it at t = 6 s (it
    yielded); agent 2 follows agent 0 in its lane 2 s behind; agent 3 drives east beside agent 0, 3 m to its left."""
    n = 100
    t = np.arange(n) * 0.1
    states = np.zeros((n, 4, 4))
    states[:, 0] = np.stack([5.0 * (t - 3.0), 0 * t, 5.0 + 0 * t, 0 * t], -1)
    states[:, 1] = np.stack([0 * t, 4.0 * (t - 6.0), 0 * t, 4.0 + 0 * t], -1)
    states[:, 2] = np.stack([5.0 * (t - 5.0), 0 * t, 5.0 + 0 * t, 0 * t], -1)
    states[:, 3] = np.stack([5.0 * (t - 3.0), 3.0 + 0 * t, 5.0 + 0 * t, 0 * t], -1)
    present = np.ones((n, 4), bool)
    export_rollout(tmp_path, "x", states, present, [1, 2, 3, 4], np.full(4, 4.5), np.full(4, 1.8), np.zeros(4, int))
    table, summary = read_scenario(tmp_path, "x")
    return build_scene_set(table, summary, SceneConfig(n_max=4, history=5, horizon=5), SplitConfig(block_frames=20))


def test_conflicts_crossing_only_and_the_later_one_yields(tmp_path):
    scene_set = _tracks(tmp_path)
    conflicts = find_conflicts(scene_set, split=None)  # whole tracks
    ids = scene_set.table.track_id
    pairs = {(str(ids[c.yielder]), str(ids[c.passer])) for c in conflicts}
    # 1 yields to 0 and to 3 is not a conflict (3 m lane away is > 2 m); 2 crosses 1's path after it passed.
    assert ("2", "1") in pairs
    assert not any({"1", "3"} == set(p) or {"1", "4"} == set(p) for p in pairs)  # following / side by side
    c = next(c for c in conflicts if (str(ids[c.yielder]), str(ids[c.passer])) == ("2", "1"))
    np.testing.assert_allclose(c.point, [0.0, 0.0], atol=0.6)
    assert abs(c.t_pass - 31) <= 2  # frame 1-based: t = 3 s


def test_auc_arrival_and_spread():
    assert auc(np.array([0.1, 0.5, 1.0]), np.array([0.2, 0.4, 1.0])) == (1 + 0 + 0.5) / 3
    assert np.isnan(auc(np.zeros(0), np.zeros(0)))
    assert cv_arrival(np.array([0.0, 0.0, 2.0, 0.0]), np.array([4.0, 3.0])) == 2.5
    assert cv_arrival(np.array([0.0, 0.0, 0.05, 0.0]), np.array([4.0, 0.0])) == float("inf")
    rng = np.random.default_rng(0)
    scene = rng.normal(0, 5.0, (50, 1, 1))
    agent = rng.normal(0, 1.0, (50, 1, 3))
    z = rng.normal(0, 0.1, (50, 8, 3))
    spread = gamma_spread(scene + agent + z, np.ones((50, 3), bool))
    assert spread["across_scenes"] > spread["across_agents"] > spread["across_z"] > 0.05
