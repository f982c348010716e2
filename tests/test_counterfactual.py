"""Counterfactual replays: exact reproduction, selfish / yielding / swapped agents in a replay, the CLI, scene
files, and ``resp eval counterfactual`` end to end on a written conflict fixture.

Every replay here has the same shapes and settings (6 slots, 8 waypoints, 30 steps, fixed-gamma policy, the
replay batch padded to 6 worlds), so the jitted replay compiles once for the whole module (the slow swap test
compiles once more, for its per-slot gamma policy).
"""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.policies import FixedGammaPolicy
from conftest import assert_pngs
from training.cli import main
from training.counterfactual.replay import _run_batch, run_counterfactual
from training.counterfactual.modes import ABOVE, ABSOLUTE, BELOW, GammaChange, mode_holds
from training.counterfactual.replay_scene import load_replay_scene, load_scene_file, save_scene_file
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


def _run(replay, altered_labels, value, code=ABSOLUTE):
    slots = [replay.labels.index(label) for label in altered_labels]
    change = GammaChange.identity(replay.n_slots).with_mode(slots, code, value)
    return run_counterfactual(replay, FixedGammaPolicy(1.0), change, STEPS, jax.random.PRNGKey(0))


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


def test_selfish_agent_deviates_less_and_others_more_yielding_the_reverse(replay):
    factual, selfish = _run(replay, ["1"], 10.0, ABOVE)
    compiled = _run_batch._cached._cache_size()
    a, b = replay.labels.index("1"), replay.labels.index("2")
    dev_f, dev_s = _deviation(factual), _deviation(selfish)
    assert factual.min_distance.min() < 3.0  # the two crossing agents do interact
    # x10 of the others' weight gamma + beta1 = 1.1, every step: gamma = 11 - 0.1, above everyone.
    np.testing.assert_allclose(selfish.gamma[:, a], 10.9, rtol=1e-6)
    assert mode_holds(selfish.gamma, selfish.acted, a, "selfish", np.arange(6) != a) == 1.0
    assert dev_s[a] < 0.5 * dev_f[a]
    assert dev_s[b] > dev_f[b] + 0.1
    others = [i for i in range(6) if i not in (a, b)]
    assert dev_s[others].sum() >= dev_f[others].sum() - 1e-6
    _, yielding = _run(replay, ["1"], 10.0, BELOW)
    assert _run_batch._cached._cache_size() == compiled  # a new mode or factor reuses the compiled replay
    np.testing.assert_allclose(yielding.gamma[:, a], 1.1 / 10 - 0.1, atol=1e-6)  # below everyone, still >= 0
    assert mode_holds(yielding.gamma, yielding.acted, a, "yielding", np.arange(6) != a) == 1.0
    assert (yielding.gamma[:, a] >= 0).all()
    assert _deviation(yielding)[b] < dev_f[b]
    # Yielding never drives against the desired control, so it never reverses: the agent stays on its route.
    assert (np.sum(yielding.final_states[:, a, 2:] * factual.final_states[:, a, 2:], axis=-1) > 0).all()


class SlotGamma(eqx.Module):
    """A responsibility policy with a fixed, different gamma per slot (to see swaps)."""

    values: jax.Array
    action_mode = "responsibility"
    filter_params = None  # any filter: the env's (agents.policies protocol)
    desired = None  # any desired policy: the env's

    def init(self, state, params, recorded=None):
        return ()

    def __call__(self, key, state, carry, params):
        return self.values.astype(state.states.dtype), carry


@pytest.mark.slow  # a second compile (another policy); test_counterfactual_modes checks the swap without one
def test_swap_exchanges_gammas_for_the_whole_replay_and_modes_do_not_recompile(replay):
    policy = SlotGamma(jnp.array([1.0, 3.0, 0.5, 2.0, 4.0, 6.0]))
    a, b = replay.labels.index("1"), replay.labels.index("2")
    base = GammaChange.identity(6)
    factual, swapped = run_counterfactual(replay, policy, base.with_swap(a, b), STEPS, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(swapped.gamma[:, a], factual.gamma[:, b])
    np.testing.assert_array_equal(swapped.gamma[:, b], factual.gamma[:, a])
    others = [i for i in range(6) if i not in (a, b)]
    np.testing.assert_array_equal(swapped.gamma[:, others], factual.gamma[:, others])
    compiled = _run_batch._cached._cache_size()
    _, selfish = run_counterfactual(replay, policy, base.with_mode([a], ABOVE, 2.0), STEPS, jax.random.PRNGKey(0))
    _, yielding = run_counterfactual(replay, policy, base.with_mode([b], BELOW, 4.0), STEPS, jax.random.PRNGKey(0))
    assert _run_batch._cached._cache_size() == compiled  # a new mode, agent or factor reuses the executable
    np.testing.assert_allclose(selfish.gamma[:, a], 2.0 * (6.0 + 0.1) - 0.1, rtol=1e-6)
    np.testing.assert_allclose(yielding.gamma[:, b], (0.5 + 0.1) / 4.0 - 0.1, rtol=1e-5)


def test_counterfactual_cli_writes_summary_plot_and_animation(fixture_cache, tmp_path, capsys):
    cache, index = fixture_cache
    out = tmp_path / "cf"
    assert main(["counterfactual", "--scene", f"{cache}:{index}", "--agent", "1", "--gamma", "x10", "--steps", str(STEPS),
                 "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["comparison.png", "counterfactual.gif", "summary.json"]
    assert_pngs(out, ["comparison.png"])
    summary = json.loads((out / "summary.json").read_text())
    agent = summary["agents"]["1"]
    assert agent["altered"] and agent["counterfactual"]["gamma_mean"] == pytest.approx(10.9)
    assert agent["mode_holds"] == 1.0
    assert agent["counterfactual"]["deviation"] < agent["factual"]["deviation"]
    assert {"min_distance", "collision", "distance_travelled", "control_effort", "deviation", "gamma_mean",
            "max_speed_component", "against_route", "arrival_s"} <= set(agent["factual"])
    assert "delay_s" in agent and "delay_censored" in agent and summary["config"]["seed"] == 0
    assert summary["reference"] == "the end of the recorded path"
    assert summary["config"]["objective"]["name"] == "paper" and "x10" in summary["config"]["changes"]["1"]
    printed = capsys.readouterr().out
    assert "* " in printed and "objective: paper" in printed
    # --swap alone (no --agent), and a yielding agent by an absolute gamma.
    assert main(["counterfactual", "--scene", f"{cache}:{index}", "--swap", "1", "2", "--agent", "3", "--mode",
                 "yielding", "--gamma", "0.5", "--steps", str(STEPS), "--out", str(tmp_path / "swap")]) == 0
    summary = json.loads((tmp_path / "swap" / "summary.json").read_text())
    assert summary["config"]["changes"] == {"1": "swapped with 2", "2": "swapped with 1",
                                            "3": "yielding: gamma 0.5 at every step"}
    assert summary["agents"]["3"]["mode_holds"] == 1.0  # 0.5 is below the unchanged agents' 1.0 at every step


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
    for bad, words in (("x0.5", "factor must be in"), ("/10", "selfish puts the agent above"), ("ten", "expected a number"),
                       ("nan", "must be finite"), ("x1e9", "factor must be in")):
        assert main(["counterfactual", "--scene", f"{cache}:{index}", "--agent", "1", "--gamma", bad, "--out", out]) == 2
        err = capsys.readouterr().err
        assert words in err and err.count("\n") == 1, err  # one line
    assert main(["counterfactual", "--scene", f"{cache}:{index}", "--agent", "1", "--mode", "yielding", "--gamma", "-0.05",
                 "--out", out]) == 2
    assert "drives against the desired control" in capsys.readouterr().err
    assert main(["counterfactual", "--scene", f"{cache}:{index}", "--out", out]) == 2
    assert "--swap A B" in capsys.readouterr().err
    assert main(["counterfactual", "--scene", f"{cache}:{index}", "--swap", "1", "99", "--out", out]) == 2
    assert "agent '99' is not in scene" in capsys.readouterr().err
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


def conflict_tracks() -> tuple[np.ndarray, np.ndarray]:
    """Two 10 s blocks, each with one crossing: a passer along +x reaching the origin at 5 s, a yielder along +y
    reaching it 1.2 s later (tracks 1, 2 in the first block; 3, 4 in the second)."""
    n_frames = 200
    t = np.arange(n_frames) * 0.1
    states = np.zeros((n_frames, 4, 4))
    present = np.zeros((n_frames, 4), bool)
    for block in (0, 1):
        tb = t - 10.0 * block
        states[:, 2 * block] = np.stack([5.0 * (tb - 5.0), 0 * t, 5.0 + 0 * t, 0 * t], -1)
        states[:, 2 * block + 1] = np.stack([0 * t, 5.0 * (tb - 6.2), 0 * t, 5.0 + 0 * t], -1)
        present[100 * block:100 * (block + 1), 2 * block:2 * block + 2] = True
    return states, present


@pytest.fixture(scope="module")
def conflict_cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("conflicts")
    states, present = conflict_tracks()
    export_rollout(root / "data", "crossings", states, present, [1, 2, 3, 4], np.full(4, 4.0), np.full(4, 1.8),
                   np.zeros(4, int))
    cache = root / "cache.npz"
    assert main(["data", "interaction", "--root", str(root / "data"), "--scenario", "crossings", "--out", str(cache),
                 "--history", "10", "--horizon", str(STEPS), "--block-frames", "100", "--test-fraction", "0.5"]) == 0
    return cache


def test_eval_counterfactual_end_to_end(conflict_cache, tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["eval", "counterfactual", "--run", "fixed:1.0", "--data", str(conflict_cache), "--lead", "1.5",
                 "--steps", str(STEPS), "--batch", "1", "--bootstrap", "50", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["counterfactual.json", "counterfactual.png"]
    assert_pngs(out, ["counterfactual.png"])
    report = json.loads((out / "counterfactual.json").read_text())
    assert {"config", "n_conflicts", "factual", "changes", "per_conflict", "timing"} <= set(report)
    assert report["n_conflicts"]["replayed"] == 1 and report["config"]["objective"]["name"] == "paper"
    assert report["factual"]["order_matches_recording"]["share"] == 1.0  # the recorded passer passes first
    assert list(report["changes"]) == ["swap", "yielder_selfish", "yielder_yielding", "passer_selfish", "passer_yielding"]
    for name, change in report["changes"].items():
        assert {"order_flip", "collision", "delay_s", "min_distance", "above_speed_limit", "against_route"} <= set(change)
        assert {"share", "ci_low", "ci_high", "n"} <= set(change["order_flip"])
        assert set(change["delay_s"]) == {"yielder", "passer"}
        assert {"mean", "median", "ci_low", "ci_high", "values"} <= set(change["delay_s"]["yielder"])
        assert change["against_route"] == 0
        if name != "swap":
            assert change["mode_holds"]["share_of_replays"] == 1.0
    # alone from the replay's start (1.5 s before the passer passed), each at its 5 m/s: the passer needs 1.5 s,
    # the yielder (6.2 s - 5 s + 1.5 s) 2.7 s
    alone = report["per_conflict"][0]["desired_arrival_s"]
    assert alone["passer"] == pytest.approx(1.5, abs=0.15) and alone["gap_s"] == pytest.approx(1.2, abs=0.15)
    assert report["factual"]["desired_arrival_gap_s"]["n"] == 1
    worlds = report["per_conflict"][0]["worlds"]  # the gammas each world's filter used: fixed 1, then the modes'
    assert worlds["factual"]["gamma_mean_yielder"] == pytest.approx(1.0) == worlds["factual"]["gamma_mean_passer"]
    assert worlds["yielder_selfish"]["gamma_mean_yielder"] > 5 * worlds["yielder_selfish"]["gamma_mean_passer"]
    assert worlds["yielder_yielding"]["gamma_mean_yielder"] < worlds["yielder_yielding"]["gamma_mean_passer"] / 5
    weights = report["factual"]["weight_ratio"]  # fixed gamma 1 for both: weights 1.1 and 1.1
    assert weights["n"] == 1 and weights["median"] == pytest.approx(1.0) and weights["share_decade"] == 0.0
    from training.counterfactual.evaluate import weight_ratios
    made = [{"worlds": {"factual": {"gamma_mean_yielder": gy, "gamma_mean_passer": gp}}}
            for gy, gp in ((0.001, 0.01), (0.0, 9.9), (4.9, 0.4))]  # weights 0.101 / 0.11, 0.1 / 10, 5 / 0.5
    ratios = weight_ratios(made, 0.1)
    assert ratios["median"] == pytest.approx(0.11 / 0.101) and ratios["share_decade"] == pytest.approx(2 / 3)
    assert weight_ratios([], 0.1) == {"n": 0}
    swap = report["changes"]["swap"]  # equal gammas: the swap changes nothing
    assert swap["order_flip"]["share"] == 0.0 and swap["delay_s"]["yielder"]["values"] == [0.0]
    assert "order flip" in capsys.readouterr().out
