"""`resp simulate` end to end (small), the metrics' bookkeeping, and its errors."""

import json

import numpy as np
import pytest

from resp_env.rollout import Trajectory
from conftest import assert_pngs
from training.cli import main
from training.simulate import agent_episodes


# Slow marker (issue 33): closed-loop episodes, plots and a GIF end to end (about 50 s); assertions unchanged.
@pytest.mark.slow
def test_simulate_writes_metrics_plots_and_animation(tmp_path, capsys):
    out = tmp_path / "sim"
    code = main(["simulate", "--scenario", "intersection", "--policy", "fixed:0.5", "--episodes", "3", "--batch", "2",
                 "--steps", "40", "--seed", "1", "--out", str(out)])
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["episode.gif", "metrics.json", "summary.png"]
    assert_pngs(out, ["summary.png"])
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["config"]["seed"] == 1 and metrics["config"]["episodes"] == 3
    assert metrics["config"]["action_mode"] == "responsibility"
    assert set(metrics) >= {"safety", "efficiency", "deviation", "gamma", "timing"}
    assert metrics["gamma"]["mean"] == 0.5 and metrics["gamma"]["std"] == 0.0
    assert metrics["safety"]["agents"] >= 3 * 4  # at least the initial agents of every episode
    assert metrics["efficiency"]["mean_speed"]["mean"] > 1.0
    assert metrics["safety"]["min_distance"]["count"] == 3
    assert "gamma mean 0.5" in capsys.readouterr().out


def test_simulate_rejects_bad_policies(tmp_path, capsys):
    assert main(["simulate", "--policy", "fixed:x", "--out", str(tmp_path)]) == 2
    assert "needs a number" in capsys.readouterr().err
    assert main(["simulate", "--policy", str(tmp_path / "nope"), "--out", str(tmp_path)]) == 2
    assert "no such resp model config" in capsys.readouterr().err


def test_agent_episodes_follow_agents_across_reused_slots():
    # One env, one slot: agent 0 acts at steps 0-1 and exits at step 1; agent 1 enters the slot at step 2.
    t, b, n = 4, 1, 1
    ids = np.array([0, 0, 1, 1, -1]).reshape(t + 1, b, n)
    acted = np.array([1, 1, 1, 1], bool).reshape(t, b, n)
    arrived = np.array([0, 1, 0, 0], bool).reshape(t, b, n)
    zeros = np.zeros((t, b, n), bool)
    traj = Trajectory(
        states=np.zeros((t + 1, b, n, 4)), present=np.ones((t + 1, b, n), bool), agent_id=ids,
        radii=np.ones((t + 1, b, n)), route=np.zeros((t + 1, b, n, 2, 2)), u_des=np.zeros((t, b, n, 2)),
        u_safe=np.zeros((t, b, n, 2)), gamma=np.zeros((t, b, n)), slack=np.zeros((t, b)),
        filter_resolved=np.zeros((t, b), bool), filter_fallback=np.zeros((t, b), bool), min_distance=np.zeros((t, b)),
        rewards=np.zeros((t, b, n)), terminated=arrived, truncated=zeros, collided=zeros, arrived=arrived, acted=acted,
        episode_done=np.zeros((t, b), bool), final_states=np.zeros((t, b, n, 4)), arrivals_held=np.zeros((t, b), int),
    )
    records = agent_episodes(traj)
    assert records["entry"].tolist() == [0, 2] and records["exit"].tolist() == [1, -1]
