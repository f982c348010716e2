"""Every checkpoint kind loads in a fresh process that imported nothing but ``agents.checkpoint`` (the kind table
is the only registry), and a malformed checkpoint is a one-line ``ValueError`` naming the file."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
import pytest

from agents.checkpoint import MODEL_KINDS, load_model, save_model
from agents.desired_model import DesiredModel, DesiredModelConfig
from agents.mlp_cvae import MLPCVAE, MLPCVAEConfig
from agents.model import ResponsibilityModel
from agents.transformer_cvae import TransformerCVAE, TransformerCVAEConfig

TINY = dict(n_layers=1, n_heads=1, embed=8, hidden=8, latent=2, history_steps=3)
REPO = Path(__file__).resolve().parents[1]


def _models() -> dict[str, ResponsibilityModel]:
    key = jax.random.PRNGKey(0)
    return {
        "mlp_cvae": MLPCVAE(MLPCVAEConfig(), key),
        "transformer_cvae": TransformerCVAE(TransformerCVAEConfig(**TINY), key),
        "direct_u": TransformerCVAE(TransformerCVAEConfig(direct_u=True, **TINY), key),
        "desired": DesiredModel(DesiredModelConfig(hidden=8), key),
    }


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    root = tmp_path_factory.mktemp("kinds")
    models = _models()
    assert {type(m).KIND for m in models.values()} == set(MODEL_KINDS)  # every kind of the table is exercised
    return {name: (save_model(root / name, model), model) for name, model in models.items()}


def test_every_kind_loads_in_a_fresh_process(saved):
    script = textwrap.dedent(
        """
        import sys, json, jax, numpy as np, equinox as eqx
        from agents.checkpoint import load_model
        out = {}
        for stem in sys.argv[1:]:
            model = load_model(stem)
            leaves = jax.tree_util.tree_leaves(eqx.filter(model, eqx.is_array))
            out[stem] = [type(model).KIND, float(sum(np.abs(np.asarray(x)).sum() for x in leaves))]
        print(json.dumps(out))
        """
    )
    stems = [str(stem) for stem, _ in saved.values()]
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-c", script, *stems], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    loaded = json.loads(done.stdout.strip().splitlines()[-1])
    for stem, model in saved.values():
        kind, total = loaded[str(stem)]
        assert kind == type(model).KIND
        expected = sum(float(np.abs(np.asarray(x)).sum()) for x in jax.tree_util.tree_leaves(eqx.filter(model, eqx.is_array)))
        np.testing.assert_allclose(total, expected, rtol=1e-6)


def test_loaded_models_share_one_interface(saved):
    for name, (stem, model) in saved.items():
        if name == "desired":
            continue  # a desired policy, not a responsibility model
        loaded = load_model(stem)
        assert isinstance(loaded, ResponsibilityModel) and loaded.config == model.config
        assert loaded.predicts_gamma == (name != "direct_u")
        assert loaded.filter_params == model.filter_params


def test_malformed_checkpoint_is_one_line_naming_the_file(saved, tmp_path):
    stem, _ = saved["transformer_cvae"]
    leaves = Path(str(stem) + ".eqx").read_bytes()
    header = json.loads(Path(str(stem) + ".json").read_text())
    cases = {
        "truncated": (leaves[: len(leaves) // 2], json.dumps(header), ".eqx"),
        "empty": (b"", json.dumps(header), ".eqx"),
        "binary_json": (leaves, "\x00\xff garbage", ".json"),
        "bad_config": (leaves, json.dumps({**header, "config": {**header["config"], "embed": "x"}}), ".json"),
        "wrong_kind": (leaves, json.dumps({**header, "kind": "nope"}), ".json"),
    }
    for name, (leaf_bytes, header_text, culprit) in cases.items():
        (tmp_path / f"{name}.eqx").write_bytes(leaf_bytes)
        (tmp_path / f"{name}.json").write_bytes(header_text.encode("utf-8", "surrogateescape"))
        with pytest.raises(ValueError) as err:
            load_model(tmp_path / name)
        message = str(err.value)
        assert "\n" not in message and f"{name}{culprit}" in message, (name, message)
        assert len(message) < 400, (name, message)
