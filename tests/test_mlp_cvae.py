"""The MLP responsibility CVAE: config validation, both latents, closed-form KL, checkpoint round trip."""

import json
import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.checkpoint import load_model, save_model
from agents.mlp_cvae import MLPCVAE, MLPCVAEConfig
from training.data.corridor import generate_corridor, to_scene_samples


@pytest.fixture(scope="module")
def samples():
    return to_scene_samples(generate_corridor(8, seed=0, progress=False))


def one(samples, i=0):
    return jax.tree.map(lambda a: jnp.asarray(a[i]), samples)


@pytest.mark.parametrize(
    "values, message",
    [
        ({"latent": "gaussian"}, "latent must be one of"),
        ({"gamma_activation": "relu"}, "gamma_activation must be one of"),
        ({"sigma": -0.1}, "sigma must be a positive number"),
        ({"hidden_width": 0}, "hidden_width must be a positive integer"),
        ({"latent": "discrete", "n_categories": 1}, "n_categories"),
        ({"filter": {"solver": "osqp"}}, "solver must be one of"),
    ],
)
def test_bad_config_values_are_rejected(values, message):
    with pytest.raises(ValueError, match=message):
        MLPCVAEConfig.from_dict(values)


def test_from_dict_rejects_unknown_keys():
    with pytest.raises(ValueError, match="unknown MLPCVAEConfig option"):
        MLPCVAEConfig.from_dict({"latnet": "continuous"})
    config = MLPCVAEConfig(latent="discrete", sigma=0.1)
    assert MLPCVAEConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


def test_paper_defaults():
    config = MLPCVAEConfig()
    model = MLPCVAE(config, jax.random.PRNGKey(0))
    assert (config.hidden_layers, config.hidden_width, config.latent_size) == (3, 16, 2)
    assert model.decoder.depth == 3 and model.decoder.width_size == 16 and model.decoder.activation is jnp.tanh
    assert MLPCVAEConfig(latent="discrete").n_components == 4


@pytest.mark.parametrize("latent", ["continuous", "discrete"])
def test_both_paths_have_the_documented_shapes(samples, latent):
    model = MLPCVAE(MLPCVAEConfig(latent=latent), jax.random.PRNGKey(1))
    scene = one(samples)
    u_hat, gamma, kl = model.reconstruct(jax.random.PRNGKey(2), scene)
    assert u_hat.shape == (2, 2) and gamma.shape == (2,) and kl.shape == ()
    assert float(kl) >= -1e-6
    np.testing.assert_allclose(float(gamma.sum()), 1.0, atol=1e-5)  # softmax activation: gamma_1 + gamma_2 = 1
    pred = model.sample(jax.random.PRNGKey(3), scene, 3)
    assert pred.gamma.shape == (3, 2) and pred.u_hat.shape == (3, 2, 2) and pred.slack.shape == (3,)
    assert np.all(np.isfinite(pred.u_hat))
    if latent == "discrete":
        z = model.sample_latent(model.prior_params(scene), jax.random.PRNGKey(4), relaxed=False)
        assert sorted(np.asarray(z).tolist()) == [0.0, 0.0, 1.0, 1.0]  # two one-hot blocks of two categories
    with pytest.raises(ValueError, match="agent slots"):
        model.scene_features(samples)  # a batch must be vmapped, not passed whole


def test_continuous_kl_matches_monte_carlo():
    model = MLPCVAE(MLPCVAEConfig(), jax.random.PRNGKey(0))
    q = jnp.array([0.3, -0.5, -1.0, 0.4])  # [mu, log_var]
    p = jnp.array([0.0, 0.2, 0.3, -0.2])
    z = q[:2] + jnp.exp(0.5 * q[2:]) * jax.random.normal(jax.random.PRNGKey(5), (200_000, 2))

    def log_normal(x, mu, log_var):
        return jnp.sum(-0.5 * ((x - mu) ** 2 / jnp.exp(log_var) + log_var + jnp.log(2 * jnp.pi)), -1)

    mc = jnp.mean(log_normal(z, q[:2], q[2:]) - log_normal(z, p[:2], p[2:]))
    np.testing.assert_allclose(float(model.kl(q, p)), float(mc), atol=1e-2)


def test_discrete_kl_is_the_categorical_kl():
    model = MLPCVAE(MLPCVAEConfig(latent="discrete"), jax.random.PRNGKey(0))
    q, p = jnp.array([2.0, 0.0, -1.0, 1.0]), jnp.array([0.0, 0.0, 0.5, 0.5])
    qp = jax.nn.softmax(q.reshape(2, 2)), jax.nn.softmax(p.reshape(2, 2))
    expected = jnp.sum(qp[0] * (jnp.log(qp[0]) - jnp.log(qp[1])))
    np.testing.assert_allclose(float(model.kl(q, p)), float(expected), rtol=1e-5)


def test_fixed_sigma_gets_no_gradient_and_learned_does():
    for mode, expect_grad in (("fixed", False), ("learned", True)):
        model = MLPCVAE(MLPCVAEConfig(sigma_mode=mode), jax.random.PRNGKey(0))
        grads = eqx.filter_grad(lambda m: jnp.sum(jnp.log(m.sigma())))(model)
        assert bool(jnp.any(grads.log_sigma != 0)) == expect_grad


def test_checkpoint_round_trip(samples, tmp_path):
    model = MLPCVAE(MLPCVAEConfig(latent="discrete", sigma=0.05), jax.random.PRNGKey(7))
    stem = save_model(tmp_path / "ckpt" / "model", model, {"note": "test"})
    loaded = load_model(stem.with_suffix(".json"))
    assert loaded.config == model.config
    for a, b in zip(jax.tree.leaves(model), jax.tree.leaves(loaded)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    scene = one(samples, 3)
    np.testing.assert_allclose(
        model.sample(jax.random.PRNGKey(0), scene, 2).u_hat, loaded.sample(jax.random.PRNGKey(0), scene, 2).u_hat
    )


def test_bad_checkpoints_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "nothing")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a resp model config"):
        load_model(tmp_path / "bad")
    model = MLPCVAE(MLPCVAEConfig(), jax.random.PRNGKey(0))
    stem = save_model(tmp_path / "m", model)
    header = json.loads(stem.with_suffix(".json").read_text())
    header["config"]["hidden_width"] = 32  # leaves no longer match the config
    stem.with_suffix(".json").write_text(json.dumps(header))
    with pytest.raises(ValueError, match="does not match the mlp_cvae model of m.json"):
        load_model(stem)


def test_agents_do_not_import_the_training_stack():
    code = (
        "import sys, agents.mlp_cvae, agents.checkpoint\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('optax', 'training'))\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
