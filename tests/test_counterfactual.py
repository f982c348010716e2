"""Counterfactual replays: exact reproduction, the effect of a selfish agent, INTERACTION fixtures, scene files.

Every replay here has the same shapes and settings (6 slots, 8 waypoints, 30 steps, fixed-gamma policy), so the
jitted replay compiles once for the whole module.
"""

import json

import jax
import numpy as np
import pytest

from agents.policies import FixedGammaPolicy
from conftest import assert_pngs
from training.cli import main
from training.counterfactual import SELFISH_GAMMA, replay_params, run_counterfactual
from training.replay_scene import load_replay_scene, load_scene_file, save_scene_file
from training.data.cache import load_scene_set
from training.data.export import export_rollout

N_FRAMES = 100
STEPS = 30


def crossing_tracks() -> tuple[np.ndarray, np.ndarray]:
    """Tracks 1 (along +x) and 2 (along +y) meet at the origin at frame 30; tracks 3-6 drive far away."""
    t = np.arange(N_FRAMES) * 0.1
    states = np.zeros((N_FRAMES, 6, 4))
    speed = 5.0
    states[:, 0] = np.stack([-15 + speed * t, 0 * t, speed + 0 * t, 0 * t], -1)
    states[:, 1] = np.stack([0 * t, -15 + speed * t, 0 * t, speed + 0 * t], -1)
    for k, y in enumerate((30.0, 34.0, -30.0, -34.0)):
        states[:, 2 + k] = np.stack([-20 + 3.0 * t, y + 0 * t, 3.0 + 0 * t, 0 * t], -1)
    return states, np.ones((N_FRAMES, 6), bool)


@pytest.fixture(scope="module")
def fixture_cache(tmp_path_factory):
    """An INTERACTION-layout recording of ``crossing_tracks`` and its scene cache; returns (cache, index)."""
    root = tmp_path_factory.mktemp("interaction")
    states, present = crossing_tracks()
    export_rollout(root / "data", "crossing", states, present, [1, 2, 3, 4, 5, 6], np.full(6, 4.0), np.full(6, 1.8),
                   np.zeros(6, int))
    cache = root / "cache.npz"
    assert main(["data", "interaction", "--root", str(root / "data"), "--scenario", "crossing", "--out", str(cache),
                 "--history", "10", "--horizon", str(STEPS), "--block-frames", "50"]) == 0
    scene_set = load_scene_set(cache)
    ego_track = scene_set.table.track_id[scene_set.table.track[scene_set.scene_rows[:, 0]]]
    frames = scene_set.scene_frame()
    full = (scene_set.scene_rows >= 0).all(axis=1) & (ego_track == "1")
    index = int(np.flatnonzero(full)[np.argmin(frames[full])])
    assert frames[index] <= 20  # early enough that tracks 1 and 2 still have to cross
    return cache, index


@pytest.fixture(scope="module")
def replay(fixture_cache):
    cache, index = fixture_cache
    return load_replay_scene(f"{cache}:{index}")


def _run(replay, altered_labels, value):
    policy = FixedGammaPolicy(1.0)
    altered = np.array([label in altered_labels for label in replay.labels])
    values = np.full(replay.n_slots, value, np.float32)
    return run_counterfactual(replay, policy, altered, values, STEPS, jax.random.PRNGKey(0))


def _deviation(traj):
    return (((traj.u_safe - traj.u_des) ** 2).sum(-1) * traj.acted).sum(0)


def test_interaction_scene_replays_from_the_cache(replay):
    assert sorted(replay.labels) == ["1", "2", "3", "4", "5", "6"]
    assert replay.history is not None and replay.control is not None
    factual, _ = _run(replay, [], 1.0)
    assert factual.u_safe.shape == (STEPS, 6, 2) and np.isfinite(factual.final_states).all()
    # Agents follow their recorded paths: after 3 s the far-away agents are where the recording has them.
    slot = replay.labels.index("3")
    recorded_end = replay.future[STEPS - 1, slot]
    assert np.linalg.norm(factual.final_states[-1, slot, :2] - recorded_end) < 1.0
    assert factual.acted.all()  # the extended routes keep every agent in the replay


def test_unchanged_gamma_reproduces_the_factual_replay_exactly(replay):
    factual, counterfactual = _run(replay, ["1"], 1.0)  # altered to the value it already has
    for a, b in zip(jax.tree_util.tree_leaves(factual), jax.tree_util.tree_leaves(counterfactual)):
        np.testing.assert_array_equal(a, b)


def test_selfish_agent_deviates_less_and_others_more(replay):
    factual, selfish = _run(replay, ["1"], SELFISH_GAMMA)
    a, b = replay.labels.index("1"), replay.labels.index("2")
    dev_f, dev_s = _deviation(factual), _deviation(selfish)
    assert factual.min_distance.min() < 3.0  # the two crossing agents do interact
    assert dev_s[a] < 0.5 * dev_f[a]
    assert dev_s[b] > dev_f[b] + 0.1
    others = [i for i in range(6) if i not in (a, b)]
    assert dev_s[others].sum() >= dev_f[others].sum() - 1e-6
    _, yielding = _run(replay, ["1"], replay_params(replay, FixedGammaPolicy(1.0), STEPS).filter.gamma_floor)
    assert _deviation(yielding)[a] > dev_f[a]
    assert _deviation(yielding)[b] < dev_f[b]


def test_counterfactual_cli_writes_summary_plot_and_animation(fixture_cache, tmp_path, capsys):
    cache, index = fixture_cache
    out = tmp_path / "cf"
    assert main(["counterfactual", "--scene", f"{cache}:{index}", "--agent", "1", "--gamma", "10", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["comparison.png", "counterfactual.gif", "summary.json"]
    assert_pngs(out, ["comparison.png"])
    summary = json.loads((out / "summary.json").read_text())
    agent = summary["agents"]["1"]
    assert agent["altered"] and agent["counterfactual"]["gamma_mean"] == pytest.approx(10.0)
    assert agent["counterfactual"]["deviation"] < agent["factual"]["deviation"]
    assert set(agent["factual"]) == {"min_distance", "collision", "distance_travelled", "control_effort",
                                     "deviation", "gamma_mean"}
    assert "delay_s" in agent and summary["config"]["seed"] == 0
    assert "* " in capsys.readouterr().out


def test_scene_file_round_trip_and_replay(replay, tmp_path):
    path = save_scene_file(tmp_path / "scene.npz", replay)
    loaded = load_scene_file(path)
    for a, b in zip(jax.tree_util.tree_leaves(replay.scene), jax.tree_util.tree_leaves(loaded.scene)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(loaded.history.mask, replay.history.mask)
    f_cache, _ = _run(replay, [], 1.0)
    f_file, _ = _run(loaded, [], 1.0)
    np.testing.assert_array_equal(f_cache.final_states, f_file.final_states)
    assert loaded.labels == [str(i) for i in range(6)]  # scene files name agents by agent_id


def test_bad_input_gets_clear_errors(fixture_cache, replay, tmp_path, capsys):
    cache, index = fixture_cache
    out = str(tmp_path / "x")
    assert main(["counterfactual", "--scene", f"{cache}:{index}", "--agent", "99", "--out", out]) == 2
    assert "agent '99' is not in scene" in capsys.readouterr().err
    assert main(["counterfactual", "--scene", f"{cache}:999999", "--agent", "1", "--out", out]) == 2
    assert "out of range" in capsys.readouterr().err
    assert main(["counterfactual", "--scene", f"{cache}:{index}", "--agent", "1", "--mode", "posterior",
                 "--out", out]) == 2
    assert "needs a learned responsibility checkpoint" in capsys.readouterr().err
    bad = tmp_path / "bad.npz"
    np.savez(bad, states=np.zeros((2, 4)))
    assert main(["counterfactual", "--scene", str(bad), "--agent", "0", "--out", out]) == 2
    assert "not a resp scene file" in capsys.readouterr().err
    path = save_scene_file(tmp_path / "scene.npz", replay)
    data = dict(np.load(path))
    data["route"] = data["route"][:, :, :1]
    np.savez(tmp_path / "short.npz", **data)
    with pytest.raises(ValueError, match="route has shape"):
        load_scene_file(tmp_path / "short.npz")


def test_data_scene_writes_the_file_counterfactual_reads(fixture_cache, replay, tmp_path, capsys):
    cache, index = fixture_cache
    path = tmp_path / "scene.npz"
    assert main(["data", "scene", f"{cache}:{index}", "--out", str(path)]) == 0
    assert "agent ids" in capsys.readouterr().out
    loaded = load_scene_file(path)
    np.testing.assert_array_equal(loaded.scene.states, replay.scene.states)
    before = path.read_bytes()
    assert main(["data", "scene", f"{cache}:{index}", "--out", str(path)]) == 2  # exists: needs --overwrite
    assert "already exists" in capsys.readouterr().err and path.read_bytes() == before
