"""The yield test and its conflict labels (``training.oracle.conflicts``): conflict detection on written tracks
(crossing, following, side by side), each label rule on hand-made tracks, pair scenes, AUCs and the gamma spread
decomposition."""

import numpy as np

from training.oracle.conflicts import ConflictRules, conflict_report, find_candidates, label_conflicts, pair_samples
from training.data.export import export_rollout
from training.data.interaction import read_scenario
from training.data.scenes import SceneConfig, build_scene_set
from training.data.split import SplitConfig
from training.oracle.yield_eval import WINDOW, auc, cv_arrival, find_conflicts, gamma_spread, score_pairs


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
    assert abs(c.pet - 3.0) <= 0.25


def _crossing(t, point, t_pass, speed, heading_deg):
    """States ``(n, 4)`` of an agent on a straight line through ``point`` at time ``t_pass``."""
    d = np.array([np.cos(np.radians(heading_deg)), np.sin(np.radians(heading_deg))])
    pos = point + speed * (t - t_pass)[:, None] * d
    return np.concatenate([pos, np.broadcast_to(speed * d, pos.shape)], -1)


def _rule_tracks(tmp_path):
    """Five crossings 1 km apart, each made for one rule (ids: passer 10k + 1, yielder 10k + 2):
    10/11 kept (PET 3 s, yielder 12 m out); 20/21 PET 10 s; 30/31 yielder 45 m out at t_pass (15 m/s);
    40/41 the yielder waits 6 m behind a leader (id 43) in its lane; 50/51 the passer appears 0.5 s before t_pass."""
    n = 160
    t = np.arange(n) * 0.1
    east, north = 0.0, 90.0
    tracks = {
        11: _crossing(t, np.array([0.0, 0.0]), 3.0, 5.0, east), 12: _crossing(t, np.array([0.0, 0.0]), 6.0, 4.0, north),
        21: _crossing(t, np.array([1000.0, 0.0]), 2.0, 5.0, east), 22: _crossing(t, np.array([1000.0, 0.0]), 12.0, 4.0, north),
        31: _crossing(t, np.array([2000.0, 0.0]), 3.0, 5.0, east), 32: _crossing(t, np.array([2000.0, 0.0]), 6.0, 15.0, north),
        41: _crossing(t, np.array([3000.0, 0.0]), 4.0, 5.0, east), 42: _crossing(t, np.array([3000.0, 0.0]), 8.0, 2.5, north),
        43: _crossing(t, np.array([3000.0, 0.0]), 5.6, 2.5, north),
        51: _crossing(t, np.array([4000.0, 0.0]), 5.0, 5.0, east), 52: _crossing(t, np.array([4000.0, 0.0]), 8.0, 4.0, north),
    }
    ids = sorted(tracks)
    states = np.stack([tracks[i] for i in ids], 1)
    present = np.ones((n, len(ids)), bool)
    present[: int(4.5 / 0.1), ids.index(51)] = False
    export_rollout(tmp_path, "r", states, present, ids, np.full(len(ids), 4.5), np.full(len(ids), 1.8),
                   np.zeros(len(ids), int))
    table, summary = read_scenario(tmp_path, "r")
    return build_scene_set(table, summary, SceneConfig(n_max=4, history=2, horizon=1), SplitConfig(block_frames=80))


def test_each_label_rule_removes_its_case(tmp_path):
    scene_set = _rule_tracks(tmp_path)
    ids = scene_set.table.track_id
    candidates = find_candidates(scene_set, split=None)
    names = {(str(ids[c.yielder]), str(ids[c.passer])) for c in candidates}
    assert {("12", "11"), ("22", "21"), ("32", "31"), ("42", "41"), ("52", "51")} <= names
    labels = label_conflicts(scene_set, candidates, split=None)
    kept = {(str(ids[c.yielder]), str(ids[c.passer])) for c in labels.conflicts}
    assert ("12", "11") in kept and ("43", "41") in kept  # the queue's leader did yield to 41
    assert not kept & {("22", "21"), ("32", "31"), ("42", "41"), ("52", "51")}
    assert labels.removed == {"pet": 1, "distance": 1, "queue": 1, "scorable": 1}
    assert labels.to_json()["n_kept"] == len(kept) == labels.n_candidates - 4
    # Loosen each rule and its case comes back.
    loose = ConflictRules(max_pet_s=20.0, max_yielder_distance=100.0, queue_distance=0.0, leads_s=(0.2,))
    back = {(str(ids[c.yielder]), str(ids[c.passer])) for c in label_conflicts(scene_set, candidates, loose, None).conflicts}
    assert {("22", "21"), ("32", "31"), ("42", "41"), ("52", "51")} <= back
    assert "PET" in conflict_report(scene_set, n=2, split=None)


def test_pair_scenes_hold_both_agents_and_are_built_when_needed(tmp_path):
    scene_set = _rule_tracks(tmp_path)
    labels = label_conflicts(scene_set, find_candidates(scene_set, split=None), split=None)
    pairs = pair_samples(scene_set, labels.conflicts, 1.0, split=None)
    assert len(pairs.keep) == len(labels.conflicts)
    s = pairs.samples
    for k, (sy, sp) in enumerate(pairs.slots):
        assert s.present[k, sy] and s.present[k, sp] and sy != sp
    # CV arrivals at lead 1 s of the kept crossing 12 -> 11: passer 1 s, yielder 4 s.
    ids = scene_set.table.track_id
    k = next(i for i, c in enumerate(labels.conflicts) if str(ids[c.yielder]) == "12")
    np.testing.assert_allclose(pairs.arrivals[list(pairs.keep).index(k)], [4.0, 1.0], atol=0.15)
    # Without a cached scene that holds both (n_max 1 caches: each scene is the ego alone) the pair scene is built.
    import dataclasses

    alone = dataclasses.replace(scene_set, scene_rows=np.concatenate([scene_set.scene_rows[:, :1],
                                                                     np.full_like(scene_set.scene_rows[:, 1:], -1)], 1))
    built = pair_samples(alone, labels.conflicts, 1.0, split=None)
    assert built.n_built == len(built.keep) > 0 and (built.slots == [0, 1]).all()


def test_score_pairs_window_averages_the_leads():
    keep = np.array([0, 1])
    arrivals = np.array([[4.0, 1.0], [3.0, 2.0]])
    per_lead = {1.0: {"keep": keep, "arrivals": arrivals, "gamma": {"g": np.array([[1.0, 2.0], [3.0, 1.0]])}},
                2.0: {"keep": keep[:1], "arrivals": arrivals[:1], "gamma": {"g": np.array([[1.0, 5.0]])}},
                4.0: {"keep": keep[1:], "arrivals": arrivals[1:], "gamma": {"g": np.array([[0.1, 9.0]])}}}
    out = score_pairs(per_lead, 2, names=("g",))
    assert out["1"]["auc_g"] == 0.5 and out["2"]["auc_g"] == 1.0 and out["1"]["auc_cv_arrival"] == 1.0
    # Window: pair 0 mean (1, 3.5), pair 1 mean (1.55, 5): both rank the yielder lower.
    assert out[WINDOW]["n_pairs"] == 2 and out[WINDOW]["auc_g"] == 1.0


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


class _SpeedModel:
    """A stand-in model whose gamma is each agent's speed (the yielder of the kept crossing is slower)."""

    class _Out:
        def __init__(self, gamma):
            self.gamma = gamma

    def encode_context(self, sample):
        return sample

    def prior(self, ctx):
        return None, None

    def posterior(self, ctx, sample):
        return None, None

    def decode(self, ctx, sample, z):
        import jax.numpy as jnp

        return self._Out(jnp.hypot(sample.states[..., 2], sample.states[..., 3]))


def test_yield_test_reports_labels_leads_and_window(tmp_path):
    from training.oracle.yield_eval import YieldConfig, yield_test

    scene_set = _rule_tracks(tmp_path)
    report = yield_test(_SpeedModel(), scene_set, lambda s: s, YieldConfig(bootstrap=20), split=None)
    labels = report["labels"]
    assert labels["n_candidates"] == sum(labels["removed"].values()) + labels["n_kept"] and labels["n_kept"] >= 2
    assert {"1", "2", "3", "4", "window_1_4"} <= set(report)
    lead_1 = report["1"]
    assert lead_1["n_pairs"] == labels["n_kept"] and lead_1["auc_prior"] == lead_1["auc_posterior"] == 1.0
    assert lead_1["auc_cv_arrival"] == 1.0 and lead_1["ci_low"] == 1.0
    assert report["window_1_4"]["n_pairs"] == labels["n_kept"] and report["window_1_4"]["auc_prior"] == 1.0
