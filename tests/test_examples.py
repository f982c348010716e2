"""``examples/ppo_sb3.py`` (skipped without the optional ``sb3`` extra; slow): a short run writes the issue's
``results.json`` contract, consistent with its per-episode details, and the learning curve. It checks the
contract, not that PPO beats the best constant (a short run does not; see docs/results.md for measured runs)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_ppo_sb3_writes_the_results_contract(tmp_path):
    out = tmp_path / "run"
    subprocess.run([sys.executable, str(REPO / "examples" / "ppo_sb3.py"), "--env-id", "resp/Corridor-v0", "--out",
                    str(out), "--total-steps", "512", "--num-envs", "4", "--episodes", "5", "--constants", "3"],
                   check=True, cwd=REPO, timeout=1200)
    results = json.loads((out / "results.json").read_text())
    assert set(results) == {"env_id", "trained", "random", "best_constant", "paired_diff", "env_steps_per_s", "wall_s"}
    assert results["env_id"] == "resp/Corridor-v0" and results["best_constant"]["action"] in (-1.0, 0.0, 1.0)
    for key in ("trained", "random", "best_constant"):
        assert set(results[key]) >= {"mean", "sem"} and np.isfinite(results[key]["mean"])
    details = json.loads((out / "details.json").read_text())
    episodes = details["per_episode"]
    diff = np.subtract(episodes["trained"], episodes["best_constant"])
    assert len(diff) == 5 and results["paired_diff"]["mean"] == pytest.approx(diff.mean())
    assert results["paired_diff"]["ci_low"] <= diff.mean() <= results["paired_diff"]["ci_high"]
    assert max(m["mean"] for m in details["constants"].values()) == pytest.approx(results["best_constant"]["mean"])
    assert (out / "learning_curve.png").stat().st_size > 1000
