"""``examples/ppo_jax.py`` (the ``rl`` extra; slow): a short run writes the issue's ``results.json`` contract (the keys
of ``examples/ppo_sb3.py`` plus the scripted rule's), consistent with its per-episode details, and the learning
curve. It checks the contract, not that PPO beats the best constant (docs/results.md has measured runs)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rejax")

REPO = Path(__file__).resolve().parents[1]
SB3_KEYS = {"env_id", "trained", "random", "best_constant", "paired_diff", "env_steps_per_s", "wall_s"}


@pytest.mark.slow
def test_ppo_jax_writes_the_results_contract(tmp_path):
    out = tmp_path / "run"
    subprocess.run([sys.executable, str(REPO / "examples" / "ppo_jax.py"), "--env-id", "resp/Corridor-v0", "--out",
                    str(out), "--total-steps", "1024", "--num-envs", "16", "--num-steps", "16", "--episodes", "4",
                    "--constants", "2", "--evaluations", "1"], check=True, cwd=REPO, timeout=1200)
    results = json.loads((out / "results.json").read_text())
    assert set(results) >= SB3_KEYS | {"scripted"}
    assert results["env_id"] == "resp/Corridor-v0" and results["best_constant"]["action"] in (-1.0, 1.0)
    for key in ("trained", "random", "best_constant", "scripted"):
        assert set(results[key]) >= {"mean", "sem"} and np.isfinite(results[key]["mean"])
    assert results["env_steps_per_s"] > 0
    details = json.loads((out / "details.json").read_text())
    episodes = details["per_episode"]
    diff = np.subtract(episodes["trained"], episodes["best_constant"])
    assert len(diff) == 4 and results["paired_diff"]["mean"] == pytest.approx(diff.mean())
    assert results["paired_diff"]["ci_low"] <= diff.mean() <= results["paired_diff"]["ci_high"]
    assert np.mean(episodes["scripted"]) == pytest.approx(results["scripted"]["mean"])
    assert (out / "learning_curve.png").stat().st_size > 1000
