"""Bad input and refused outputs on every ``resp`` command: one line ``resp: error: ...`` naming the file, exit code
2, no traceback, and every file that existed before is byte-identical afterwards (nothing is created either).

Cases: malformed npz files (empty, truncated, binary, pickled, a directory, no header) for each reader (corridor
dataset, scene cache, scene file), malformed CSV track files (binary, header only, empty), malformed checkpoints
(truncated leaves, binary config), output paths (existing run without --resume/--overwrite, --resume with other
data or a missing folder, a file where a folder is needed and the reverse, a parent that is a file, an unwritable
place) and Ctrl-C (one line saying what was saved).
"""

import json
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest

from agents.checkpoint import save_model
from agents.mlp_cvae import MLPCVAE, MLPCVAEConfig
from agents.transformer_cvae import TransformerCVAE, TransformerCVAEConfig
from training.cli import main

UNWRITABLE = Path("/proc/resp-cannot-write-here")  # not even root can create files in /proc


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _refused(argv: list[str], capsys, root: Path, *needles: str) -> str:
    """Run ``resp argv``: exit code 2, one stderr line naming ``needles``, files under ``root`` untouched."""
    before = _snapshot(root)
    capsys.readouterr()
    assert main([str(a) for a in argv]) == 2, argv
    err = capsys.readouterr().err.strip()
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("resp: error: "), (argv, err)
    assert "Traceback" not in err
    for needle in needles:
        assert str(needle) in lines[0], (argv, needle, lines[0])
    assert _snapshot(root) == before, argv
    return lines[0]


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """Malformed inputs of every kind, plus two small valid checkpoints and run folders to corrupt."""
    root = tmp_path_factory.mktemp("bad")
    np.savez(root / "valid.npz", a=np.arange(1000))
    good = (root / "valid.npz").read_bytes()
    bad = {
        "empty": b"",
        "truncated": good[: len(good) // 2],
        "binary": bytes(range(256)) * 8,
    }
    for name, data in bad.items():
        (root / f"{name}.npz").write_bytes(data)
    np.save(root / "pickled.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    (root / "pickled.npy").rename(root / "pickled.npz")
    np.savez(root / "noheader.npz", states=np.zeros((2, 4)))
    (root / "folder.npz").mkdir()
    key = jax.random.PRNGKey(0)
    mlp = root / "mlp_run"
    save_model(mlp / "model", MLPCVAE(MLPCVAEConfig(), key))
    leaves = (mlp / "model.eqx").read_bytes()
    (mlp / "model.eqx").write_bytes(leaves[: len(leaves) // 2])
    binary_json = root / "binary_json_run"
    save_model(binary_json / "model", MLPCVAE(MLPCVAEConfig(), key))
    (binary_json / "model.json").write_bytes(b"\x00\x81\xfe binary")
    transformer = root / "transformer_run"
    save_model(transformer / "model", TransformerCVAE(TransformerCVAEConfig(n_layers=1, n_heads=1, embed=8, hidden=8,
                                                                            latent=2, history_steps=3), key))
    tracks = root / "tracks" / "recorded_trackfiles"
    header = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width\n"
    for scenario, content in (("binary", b"\x89\xff\x00\x01" * 64), ("header_only", header.encode()), ("empty", b"")):
        (tracks / scenario).mkdir(parents=True)
        (tracks / scenario / "vehicle_tracks_000.csv").write_bytes(content)
    (root / "a_file").write_text("I am a file")
    return root


NPZ_CASES = ("empty", "truncated", "binary", "pickled", "noheader", "folder")


@pytest.mark.parametrize("case", NPZ_CASES)
def test_malformed_npz_is_one_line_for_every_reader(files, case, capsys):
    path = files / f"{case}.npz"
    out = files / "out"
    transformer = files / "transformer_run"
    commands = [
        ["data", "stats", path, "--plots", out],
        ["train", "transformer", "--data", path, "--out", out],
        ["eval", "transformer", "--run", transformer, "--data", path, "--out", out, "--no-baselines"],
        ["counterfactual", "--scene", f"{path}:0", "--agent", "1", "--out", out],
        ["counterfactual", "--scene", path, "--agent", "1", "--out", out],
        ["data", "scene", f"{path}:0", "--out", files / "scene_out.npz"],
        ["train", "mlp", "--data", path, "--out", out],
        ["eval", "mlp", "--run", files / "mlp_run", "--data", path, "--out", out],
    ]
    for argv in commands:
        if argv[0] == "eval" and argv[1] == "mlp":
            continue  # the truncated checkpoint of mlp_run is its own case below
        line = _refused(argv, capsys, files, path)
        assert not out.exists() and not (files / "scene_out.npz").exists(), argv
        assert "Error" not in line.split(str(path))[0]  # the message starts with the file, not an exception name


@pytest.mark.parametrize("scenario, problem", [("binary", "not a UTF-8 text CSV"), ("header_only", "header only"),
                                               ("empty", "empty file")])
def test_malformed_csv_is_one_line(files, scenario, problem, capsys):
    _refused(["data", "interaction", "--root", files / "tracks", "--scenario", scenario, "--out", files / "c.npz"],
             capsys, files, "vehicle_tracks_000.csv", problem)


def test_malformed_checkpoints_are_one_line(files, capsys):
    valid_cache = files / "valid.npz"  # never read: the checkpoint fails first or the cache is rejected by name
    _refused(["simulate", "--policy", files / "mlp_run", "--out", files / "sim"], capsys, files, "model.eqx",
             "truncated")
    _refused(["eval", "mlp", "--run", files / "mlp_run", "--data", valid_cache, "--out", files / "ev"], capsys, files,
             "model.eqx")
    _refused(["simulate", "--policy", files / "binary_json_run", "--out", files / "sim"], capsys, files, "model.json")
    _refused(["counterfactual", "--scene", "x.npz", "--policy", files / "binary_json_run" / "model", "--agent", "1",
              "--out", files / "cf"], capsys, files, "x.npz")


def test_output_paths_are_checked_before_any_work(files, capsys):
    a_file = files / "a_file"
    # A file where a folder is needed, a folder where a file is needed, a parent that is a file, no permission.
    _refused(["simulate", "--policy", "fixed:1", "--out", a_file], capsys, files, a_file, "is a file")
    _refused(["data", "corridor", "--n", "8", "--out", files / "folder.npz"], capsys, files, "folder.npz", "is a folder")
    _refused(["data", "corridor", "--n", "8", "--out", a_file / "c.npz"], capsys, files, "is a file, not a folder")
    _refused(["simulate", "--policy", "fixed:1", "--out", UNWRITABLE / "sim"], capsys, files, "cannot write")
    _refused(["data", "corridor", "--n", "8", "--out", UNWRITABLE / "c.npz"], capsys, files, "cannot write")
    _refused(["train", "transformer", "--data", files / "valid.npz", "--out", a_file], capsys, files, "is a file")
    # An existing output is kept unless --overwrite (files) or --resume/--overwrite (run folders).
    _refused(["data", "corridor", "--n", "8", "--out", files / "valid.npz"], capsys, files, "already exists",
             "--overwrite")
    _refused(["train", "mlp", "--data", files / "valid.npz", "--out", files / "mlp_run"], capsys, files,
             "mlp_run already holds", "--resume")
    _refused(["train", "transformer", "--data", files / "valid.npz", "--out", files / "transformer_run"], capsys, files,
             "already holds")
    _refused(["counterfactual", "--scene", "x:0", "--agent", "1", "--out", files / "tracks"], capsys, files,
             "already holds")
    _refused(["train", "mlp", "--data", files / "valid.npz", "--out", files / "nothing_here", "--resume"], capsys,
             files, "nothing to continue")


@pytest.mark.slow  # needs the session's demo run (demo_run), built only in the slow run
def test_existing_run_is_never_overwritten_and_resume_needs_the_same_data(demo_run, tmp_path, capsys):
    demo = demo_run
    other = tmp_path / "other.npz"
    assert main(["data", "corridor", "--n", "64", "--seed", "5", "--out", str(other)]) == 0
    metrics = (demo / "metrics.jsonl").read_bytes()
    config = (demo / "config.json").read_bytes()
    _refused(["train", "mlp", "--data", demo / "data" / "corridor_train.npz", "--out", demo, "--epochs", "2"],
             capsys, demo, "already holds", "--resume")
    line = _refused(["train", "mlp", "--data", other, "--out", demo, "--resume", "--epochs", "2"], capsys, demo,
                    "cannot resume", "data")
    assert "sha256" in line or "seed" in line
    _refused(["train", "mlp", "--data", demo / "data" / "corridor_train.npz", "--out", demo, "--resume",
              "--epochs", "2", "--lr", "0.5"], capsys, demo, "cannot resume", "learning_rate")
    assert (demo / "metrics.jsonl").read_bytes() == metrics and (demo / "config.json").read_bytes() == config
    # The README's demo command refuses to run over an existing demo.
    _refused(["demo", "--out", demo], capsys, demo, "already holds")


def test_ctrl_c_ends_with_one_line_saying_what_was_saved(monkeypatch, tmp_path, capsys):
    import training.cli.synthetic as synthetic

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(synthetic, "_data_corridor", interrupted)
    assert main(["data", "corridor", "--n", "8", "--out", str(tmp_path / "c.npz")]) == 130
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("resp: interrupted: ") and "saved" in err[0]


def test_training_interrupted_says_which_checkpoint_it_kept_and_resumes(tmp_path):
    import equinox as eqx
    import jax.numpy as jnp

    from training.train import TrainConfig, train

    states = np.random.default_rng(0).normal(size=(32, 4)).astype(np.float32)

    def loss(model, batch, key, step):
        return jnp.mean((jax.vmap(model)(batch) - batch.sum(-1, keepdims=True)) ** 2), {}

    def batches_until(stop_epoch):
        def batches(epoch):
            if epoch == stop_epoch:
                raise KeyboardInterrupt
            return (states[i : i + 8] for i in range(0, 32, 8))
        return batches

    config = TrainConfig(epochs=3, batch_size=8, progress=False)
    model = eqx.nn.Linear(4, 1, key=jax.random.PRNGKey(0))
    data = SimpleNamespace(states=states)  # the loop only counts scenes; the batches come from ``batches``
    with pytest.raises(KeyboardInterrupt, match=r"checkpoint of epoch 1 \(step 4\).*--resume"):
        train(model, loss, data, config, tmp_path, batches=batches_until(1))
    resumed = train(model, loss, data, config, tmp_path, batches=batches_until(99), resume=True)
    whole = train(model, loss, data, config, tmp_path / "whole", batches=batches_until(99))
    assert resumed.steps == whole.steps == 12
    for a, b in zip(jax.tree_util.tree_leaves(resumed.model), jax.tree_util.tree_leaves(whole.model)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)


def test_max_steps_is_exact(tmp_path):
    import equinox as eqx
    import jax.numpy as jnp

    from training.train import TrainConfig, train

    states = np.zeros((40, 4), np.float32)
    config = TrainConfig(epochs=10, batch_size=8, max_steps=7, progress=False)
    result = train(eqx.nn.Linear(4, 1, key=jax.random.PRNGKey(0)),
                   lambda m, b, k, s: (jnp.mean(jax.vmap(m)(b) ** 2), {}), SimpleNamespace(states=states), config, tmp_path,
                   batches=lambda epoch: (states[i : i + 8] for i in range(0, 40, 8)))
    assert result.steps == 7 and json.loads((tmp_path / "config.json").read_text())["train"]["max_steps"] == 7
