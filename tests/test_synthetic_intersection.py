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

from resp_env.gamma_laws import PriorityRoadLaw, on_major_road, priority_road_road_auc, sample_priority_road
from resp_env.gamma_sampler import GammaSampler
from training.data.synthetic_intersection import TRUE_GAMMA_COLUMNS, true_gamma_of
from training.yield_eval import YieldConfig, _ordered_by_truth, auc, score_pairs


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


def test_true_gamma_files_are_found_beside_their_tracks_and_bad_lines_name_file_and_line(tmp_path):
    tracks = tmp_path / "recorded_trackfiles" / "s" / "vehicle_tracks_000.csv"
    tracks.parent.mkdir(parents=True)
    tracks.write_text("track_id\n")
    assert true_gamma_of(tracks) is None  # real data: no ground truth
    truth = tmp_path / "true_gamma" / "s" / "vehicle_tracks_000.csv"
    truth.parent.mkdir(parents=True)
    truth.write_text(",".join(TRUE_GAMMA_COLUMNS) + "\n1,12.5,1,1\n2,0.4,0,0\n")
    assert true_gamma_of(tracks) == {"1": 12.5, "2": 0.4}
    truth.write_text(",".join(TRUE_GAMMA_COLUMNS) + "\n1,12.5,1,1\n2,abc,0,0\n")
    with pytest.raises(ValueError, match=r"vehicle_tracks_000.csv: line 3"):
        true_gamma_of(tracks)


def test_scores_against_the_truth_reorder_each_pair_by_its_true_gammas():
    # three conflicts (yielder, passer): the model's prior agrees with the truth on two, and the recorded order
    # follows the truth on two of three
    true = np.array([[0.5, 20.0], [15.0, 0.4], [0.6, 12.0]])
    prior = np.array([[0.2, 0.9], [0.1, 0.8], [0.7, 0.3]])
    gamma = {"prior": prior, "posterior": prior, "true": true} | _ordered_by_truth({"prior": prior, "posterior": prior}, true)
    # conflict 1: the truth says the passer (column 1) is the responsible one; the model ranks the yielder lower
    assert np.allclose(gamma["prior_vs_true"], [[0.2, 0.9], [0.8, 0.1], [0.7, 0.3]])
    per_lead = {2.0: {"keep": [0, 1, 2], "arrivals": np.ones((3, 2)), "gamma": gamma}}
    names = ("prior", "posterior", "true", "prior_vs_true", "posterior_vs_true")
    block = score_pairs(per_lead, 3, YieldConfig(bootstrap=10), names)["2"]
    assert block["auc_true"] == pytest.approx(2 / 3)
    assert block["auc_prior_vs_true"] == pytest.approx(1 / 3)
    assert block["auc_prior"] == pytest.approx(2 / 3)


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
        assert bool(int(row[3])) == bool(major[k])
        assert bool(int(row[2])) == bool(truth[k] >= law.assertive[0] * (1 - 1e-6))
    assert len(load_map(root / "maps" / f"{SCENARIO}.osm").centerlines) == 20
    assert main(["data", "interaction", "--root", str(root), "--scenario", SCENARIO, "--desired-speed", "4",
                 "--out", str(tmp_path / "c.npz")]) == 0
