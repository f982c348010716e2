"""Smoke test of the synthetic experiment's CLI at tiny sizes: demo, data corridor, eval mlp, error paths."""

import json

import pytest

from conftest import assert_pngs
from training.cli import main
from training.data.corridor import load_corridor

HEADLINE = ("gamma_w1_mean", "mode_mass", "u_w1", "wall_time_s")


FIG3 = ("fig3.png", "fig3a_true_gamma.png", "fig3b_estimated_gamma.png", "fig3c_u_x1.png")


@pytest.mark.slow  # builds the session's demo run (issue 33: ~130 s of the default suite)
def test_demo_data_and_eval_commands(demo_run, tmp_path, capsys):
    demo = demo_run
    assert_pngs(demo, FIG3 + ("loss.png",))
    metrics = json.loads((demo / "metrics.json").read_text())
    assert all(k in metrics for k in HEADLINE) and len(metrics["mode_mass"]) == 2
    report = (demo / "report.md").read_text()
    assert "fig3.png" in report and "gamma_w1_mean" in report
    for name in ("fig3.png", "fig3a_true_gamma.png", "fig3b_estimated_gamma.png", "fig3c_u_x1.png", "loss.png",
                 "config.json", "metrics.jsonl", "model.eqx", "model.json"):
        assert (demo / name).stat().st_size > 0, name

    data = tmp_path / "c.npz"
    assert main(["data", "corridor", "--n", "64", "--seed", "9", "--out", str(data)]) == 0
    assert len(load_corridor(data)) == 64 and load_corridor(data).seed == 9

    out = tmp_path / "eval"
    assert main(["eval", "mlp", "--model", str(demo), "--data", str(data), "--out", str(out), "--bins", "2",
                 "--samples-per-scene", "2"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert all(k in metrics for k in HEADLINE) and len(metrics["per_bin"]) == 2
    assert_pngs(out, FIG3)

    bad = tmp_path / "bad.npz"
    bad.write_text("not a dataset")
    capsys.readouterr()
    assert main(["eval", "mlp", "--run", str(demo), "--data", str(bad), "--out", str(tmp_path / "eval2")]) == 2
    assert "not a readable resp corridor dataset" in capsys.readouterr().err
    assert main(["train", "mlp", "--data", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "r")]) == 2
    assert "no such resp corridor dataset" in capsys.readouterr().err
