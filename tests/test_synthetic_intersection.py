"""The synthetic intersection with known gamma (``resp_env.gamma_laws.priority_road``,
``training.data.synthetic_intersection``, ``resp data synthetic``) and the yield test's scores against the truth.

Tolerances: class shares of 4,000 draws are binomial (SD <= 0.0065 at p = 0.8 per road of 2,000): 0.03 is more
than four SDs."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resp_env.gamma_laws import (PriorityRoadLaw, on_major_road, on_straight_route, priority_road_road_auc,
                                 sample_priority_road)
from resp_env.gamma_sampler import GammaSampler
from training.data.synthetic_intersection import TRUE_GAMMA_COLUMNS, desired_heading, true_gamma_of
from training.oracle.yield_eval import YieldConfig, auc, score_with_truth


def _entries(n: int) -> jnp.ndarray:
    """``(n, 4)`` states: the first half heading along x (the major road), the second along y, speed 4 m/s."""
    half = n // 2
    v = np.zeros((n, 4), np.float32)
    v[:half, 2] = np.where(np.arange(half) % 2, 4.0, -4.0)
    v[half:, 3] = np.where(np.arange(n - half) % 2, 4.0, -4.0)
    return jnp.asarray(v)


def test_priority_road_classes_follow_the_road_and_the_ranges_are_disjoint():
    law = PriorityRoadLaw()
    states = _entries(4000)
    gamma, assertive = (np.asarray(a) for a in sample_priority_road(jax.random.PRNGKey(0), states, law))
    major = np.asarray(on_major_road(states))
    assert major[:2000].all() and not major[2000:].any()
    assert abs(assertive[major].mean() - law.p_major) < 0.03
    assert abs(assertive[~major].mean() - (1 - law.p_minor)) < 0.03
    assert (gamma[assertive] >= law.assertive[0] * (1 - 1e-6)).all() and (gamma[assertive] <= law.assertive[1] * (1 + 1e-6)).all()
    assert (gamma[~assertive] >= law.yielding[0] * (1 - 1e-6)).all() and (gamma[~assertive] <= law.yielding[1] * (1 + 1e-6)).all()
    # log-uniform within a class: the log's median sits mid-range
    mid = 0.5 * (np.log(law.assertive[0]) + np.log(law.assertive[1]))
    assert abs(np.median(np.log(gamma[assertive])) - mid) < 0.05
    # the road-only predictor's AUC over major-minor pairs is the closed form
    minor_first = gamma[2000:]
    empirical = auc(minor_first, gamma[:2000])  # P(gamma_minor < gamma_major)
    road_only = np.where(assertive[2000:] == assertive[:2000], 0.5, (~assertive[2000:] & assertive[:2000]).astype(float))
    assert abs(road_only.mean() - priority_road_road_auc(law)) < 0.03
    assert empirical >= road_only.mean() - 0.03  # within a class gamma carries no order, across classes it does
    assert abs(priority_road_road_auc(law) - 0.80) < 1e-12


def test_the_sampler_kind_draws_the_law_and_bad_laws_are_refused():
    sampler = GammaSampler(kind="priority_road")
    gamma = np.asarray(sampler.sample(jax.random.PRNGKey(1), _entries(8), jnp.ones(8, bool)))
    assert gamma.shape == (8,) and ((gamma >= 0.3 - 1e-6) & (gamma <= 30.0 + 1e-5)).all()
    with pytest.raises(ValueError, match="yielding range"):
        PriorityRoadLaw(yielding=(0.3, 20.0))
    with pytest.raises(ValueError, match="probabilities"):
        PriorityRoadLaw(p_major=1.5)
    with pytest.raises(ValueError, match="priority basis"):
        PriorityRoadLaw(basis="lane")


def test_the_route_basis_puts_straight_routes_on_the_priority_side():
    from scenarios.intersection import ROUTES, IntersectionConfig, route_table

    table = jnp.asarray(route_table(IntersectionConfig()))  # (arms, kinds, W, 2), straight routes padded at the end
    routes = table.reshape(-1, *table.shape[2:])
    straight = np.asarray(on_straight_route(routes)).reshape(table.shape[:2])
    assert straight[:, ROUTES.index("straight")].all()
    assert not straight[:, ROUTES.index("left")].any() and not straight[:, ROUTES.index("right")].any()
    # 4,000 agents on the 12 routes: the class follows the route, not the road
    law = PriorityRoadLaw(basis="route")
    pick = np.arange(4000) % routes.shape[0]
    states = _entries(4000)
    with pytest.raises(ValueError, match="needs the agents' routes"):
        sample_priority_road(jax.random.PRNGKey(0), states, law)
    _, assertive = (np.asarray(a) for a in sample_priority_road(jax.random.PRNGKey(0), states, law, routes[pick]))
    on_straight = straight.reshape(-1)[pick]
    assert abs(assertive[on_straight].mean() - law.p_major) < 0.03
    assert abs(assertive[~on_straight].mean() - (1 - law.p_minor)) < 0.03
    sampler = GammaSampler(kind="priority_road", priority_law=law)
    gamma = np.asarray(sampler.sample(jax.random.PRNGKey(2), states[:12], jnp.ones(12, bool), routes))
    assert gamma.shape == (12,) and np.isfinite(gamma).all()


def test_true_gamma_files_are_found_beside_their_tracks_and_bad_lines_name_file_and_line(tmp_path):
    tracks = tmp_path / "recorded_trackfiles" / "s" / "vehicle_tracks_000.csv"
    tracks.parent.mkdir(parents=True)
    tracks.write_text("track_id\n")
    assert true_gamma_of(tracks) is None  # real data: no ground truth
    truth = tmp_path / "true_gamma" / "s" / "vehicle_tracks_000.csv"
    truth.parent.mkdir(parents=True)
    truth.write_text(",".join(TRUE_GAMMA_COLUMNS) + "\n1,12.5,1,1,1\n2,0.4,0,0,0\n")
    assert true_gamma_of(tracks) == {"1": 12.5, "2": 0.4}
    truth.write_text(",".join(TRUE_GAMMA_COLUMNS) + "\n1,12.5,1,1,1\n2,abc,0,0,0\n")
    with pytest.raises(ValueError, match=r"vehicle_tracks_000.csv: line 3"):
        true_gamma_of(tracks)


def test_scores_against_the_truth_reorder_each_pair_by_its_true_gammas():
    # four conflicts (yielder, passer): the model's prior agrees with the truth on two of the three decisive
    # pairs; the recorded order follows the truth on two of three; the fourth pair is of one class (2x apart)
    import types

    true_gamma = np.array([0.5, 20.0, 15.0, 0.4, 0.6, 12.0, 11.0, 22.0])  # per track
    conflicts = [types.SimpleNamespace(yielder=2 * k, passer=2 * k + 1) for k in range(4)]
    prior = np.array([[0.2, 0.9], [0.1, 0.8], [0.7, 0.3], [0.5, 0.6]])
    per_lead = {2.0: {"keep": [0, 1, 2, 3], "arrivals": np.ones((4, 2)), "gamma": {"prior": prior, "posterior": prior}}}
    report = score_with_truth(per_lead, types.SimpleNamespace(conflicts=conflicts), true_gamma,
                              YieldConfig(bootstrap=10), ("prior", "posterior"))
    # conflict 1: the truth says the passer (column 1) is the responsible one; the model ranks the yielder lower
    assert np.allclose(per_lead[2.0]["gamma"]["prior_vs_true"][:3], [[0.2, 0.9], [0.8, 0.1], [0.7, 0.3]])
    block, decisive = report["2"], report["truth_decisive"]["2"]
    assert block["n_pairs"] == 4 and decisive["n_pairs"] == 3 and report["truth_decisive"]["ratio_min"] == 3.0
    assert block["auc_true"] == pytest.approx(3 / 4) and decisive["auc_true"] == pytest.approx(2 / 3)
    assert decisive["auc_prior_vs_true"] == pytest.approx(1 / 3)
    assert block["auc_prior_vs_true"] == pytest.approx(2 / 4)
    assert decisive["auc_prior"] == pytest.approx(2 / 3)
    # without ground truth: the plain blocks only
    plain = score_with_truth({2.0: {"keep": [0], "arrivals": np.ones((1, 2)), "gamma": {"prior": prior[:1]}}},
                             types.SimpleNamespace(conflicts=conflicts), None, YieldConfig(bootstrap=10), ("prior",))
    assert "truth_decisive" not in plain and "auc_true" not in plain["2"]


def test_the_exported_heading_is_the_one_the_linear_feedback_steered_to():
    import types

    psi = np.array([[[0.3, -2.0]], [[0.5, 1.0]]])  # (T, B, N): the heading u_des aimed at
    vel = np.array([[[[1.0, 0.5], [0.0, 0.0]]], [[[2.0, -1.0], [0.2, 0.1]]], [[[1.0, 1.0], [0.0, 3.0]]]])
    k, v_d = 0.5, 4.0
    u_des = k * (v_d * np.stack([np.cos(psi), np.sin(psi)], -1) - vel[:-1])
    trajectory = types.SimpleNamespace(states=np.concatenate([np.zeros_like(vel), vel], -1), u_des=u_des,
                                       present=np.ones(vel.shape[:-1], bool), agent_id=np.array([[[0, 1]], [[0, 1]], [[0, 7]]]))
    heading = desired_heading(trajectory, k)
    np.testing.assert_allclose(heading[:2], psi, atol=1e-12)
    # the last state: the same agent keeps its last aim, a new one (id 7) takes its velocity's heading
    np.testing.assert_allclose(heading[2, 0], [0.5, np.pi / 2], atol=1e-6)


@pytest.mark.slow
def test_a_synthetic_intersection_reads_back_with_its_truth_map_and_entry_classes(tmp_path):
    """``resp data synthetic`` end to end on a small dataset: the tracks read back through the real-data reader,
    every track has its true gamma, the class follows the entry heading (the arrival drew its gamma from the
    scene it entered), the map loads, the simulation is collision-free, and the cache command reads it."""
    import json

    from training.cli import main
    from training.data.interaction import read_scenario
    from training.data.maps import load_map
    from training.data.synthetic_intersection import SCENARIO, true_gamma_table

    root = tmp_path / "syn"
    assert main(["data", "synthetic", "--out", str(root), "--episodes", "2", "--steps", "300", "--seed", "3"]) == 0
    record = json.loads((root / "synthetic.json").read_text())
    assert record["summary"]["colliding_episodes"] == 0 and record["summary"]["tracks"] > 10
    assert record["config"]["law"]["basis"] == "route" and record["config"]["entry_speed_fraction"] == 0.5
    assert 0 < record["summary"]["priority_tracks"] < record["summary"]["tracks"]
    table, _ = read_scenario(root, SCENARIO)
    truth = true_gamma_table(table)
    assert truth is not None and np.isfinite(truth).all() and table.n_tracks == record["summary"]["tracks"]
    law = PriorityRoadLaw()
    first = np.searchsorted(table.track, np.arange(table.n_tracks))  # rows are sorted by (track, frame)
    major = np.abs(table.vx[first]) >= np.abs(table.vy[first])
    classes = {}
    for path in table.files:
        name = Path(path).name
        lines = (root / "true_gamma" / SCENARIO / name).read_text().splitlines()[1:]
        classes |= {(name, line.split(",")[0]): line.split(",") for line in lines}
    for k in range(table.n_tracks):
        row = classes[(Path(table.files[int(table.source[k])]).name, str(table.track_id[k]))]
        assert bool(int(row[3])) == bool(major[k]) and row[4] in ("0", "1")
        assert bool(int(row[2])) == bool(truth[k] >= law.assertive[0] * (1 - 1e-6))
    assert len(load_map(root / "maps" / f"{SCENARIO}.osm").centerlines) == 20
    assert main(["data", "interaction", "--root", str(root), "--scenario", SCENARIO, "--desired-speed", "4",
                 "--out", str(tmp_path / "c.npz")]) == 0
    # the cache's discs are the simulated ones (footprint 2r x 2r, half_width radius r), and the record names the
    # training flags of the simulation's filter
    from training.data.synthetic_intersection import SyntheticIntersectionConfig, simulation_params

    scenario, params = simulation_params(SyntheticIntersectionConfig())
    radii = np.load(tmp_path / "c.npz")["radius"]
    np.testing.assert_allclose(np.unique(radii), np.unique(np.asarray(scenario.config.radius)), atol=1e-3)
    assert record["train_flags"] == (f"--cbf-kind conflict_point --cbf-margin {params.filter.cbf.margin:g} "
                                     f"--objective {params.filter.objective}")


def test_order_by_gap_bins_decisive_pairs_by_their_free_flow_arrival_gap():
    import types

    from training.synthetic.order import free_flow_arrival, order_by_gap

    # three tracks along x through the origin, entering at frames 1, 3 and 51 (0.1, 0.3, 5.1 s) 20 m before it at
    # 4 m/s: free-flow arrivals 5.1, 5.3 and 10.1 s
    frames = np.arange(60)
    track, frame, x = [], [], []
    for k, first in enumerate((1, 3, 51)):
        track += [k] * len(frames)
        frame += list(first + frames)
        x += list(-20.0 + 0.4 * frames)
    table = types.SimpleNamespace(track=np.array(track), frame=np.array(frame), x=np.array(x), y=np.zeros(len(x)))
    point = np.zeros(2)
    assert free_flow_arrival(table, 1, point, 4.0) == pytest.approx(0.3 + 20.0 / 4.0)
    truth = np.array([20.0, 0.5, 0.4])
    conflicts = [types.SimpleNamespace(yielder=1, passer=0, point=point),   # gap 0.2 s, the higher gamma first
                 types.SimpleNamespace(yielder=0, passer=2, point=point)]   # gap -5 s, the later arrival first
    report = order_by_gap(table, truth, conflicts, 4.0)
    assert report["n_pairs"] == 2 and report["n_decisive"] == 2 and report["n_within_reach"] == 1
    first, last = report["bins"][0], report["bins"][-1]
    assert first["n_decisive"] == 1 and first["higher_gamma_first"] == 1.0 and first["earlier_arrival_first"] == 1.0
    assert last["n_decisive"] == 1 and last["higher_gamma_first"] == 0.0 and last["earlier_arrival_first"] == 0.0
    assert report["auc_true_within_reach"] == 1.0 and report["auc_true_beyond_reach"] == 0.0
    assert order_by_gap(table, truth, [], 4.0) == {"n_pairs": 0, "bins": []}
