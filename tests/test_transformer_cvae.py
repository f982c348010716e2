"""Transformer responsibility CVAE: equivariance, padding, NaN-free masking, checkpoints, overfitting."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.checkpoint import load_model, save_model
from agents.transformer_cvae import TransformerCVAE, TransformerCVAEConfig
from training.transformer.train import TransformerTrainConfig, synthetic_scene_samples, train_transformer

TINY = TransformerCVAEConfig(
    n_layers=1, n_heads=2, embed=8, hidden=16, latent=4, history_steps=4, activation="none",
    desired="constant_acceleration",
)


def _scene(seed=0, n_agents=4, n_present=3):
    batch = synthetic_scene_samples(seed, 1, n_agents=n_agents, history=4, horizon=4, n_present=n_present)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), batch)


def _permute(sample, perm):
    """Permute the agent axis of every field (agent axis: -1 for (..., N), -2 for (..., N, 2/4/6))."""

    def go(path, x):
        name = jax.tree_util.keystr(path)
        if x.ndim == 0 or "ego" in name:
            return x
        per_agent_axis = {"history": 1, "history_mask": 1, "future": 1, "future_mask": 1}
        axis = next((a for k, a in per_agent_axis.items() if f".{k}" == name), None)
        if axis is None:
            axis = x.ndim - 2 if name.endswith(("states", ".u", "u_des", "recent_accel")) else x.ndim - 1
        return jnp.take(x, jnp.asarray(perm), axis=axis)

    return jax.tree_util.tree_map_with_path(go, sample)


@pytest.fixture(scope="module")
def model():
    return TransformerCVAE(TINY, jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def predict(model):
    @jax.jit
    def run(sample):
        ctx = model.encode_context(sample)
        p_mean, p_log_var = model.prior(ctx)
        q_mean, _ = model.posterior(ctx, sample)
        pred = model.decode(ctx, sample, p_mean)
        return dict(gamma=pred.gamma, u_hat=pred.u_hat, prior_mean=p_mean, prior_log_var=p_log_var, post_mean=q_mean)

    return run


def test_permuting_agents_permutes_outputs(predict):
    sample = _scene(0)
    perm = np.array([2, 0, 3, 1])
    out = predict(sample)
    out_perm = predict(_permute(sample, perm))
    for key in out:
        np.testing.assert_allclose(np.asarray(out_perm[key]), np.asarray(out[key])[perm], atol=2e-5, err_msg=key)


def test_padded_agents_do_not_change_present_agents(model, predict):
    sample = _scene(1, n_agents=4, n_present=3)
    out = predict(sample)
    # Garbage in the padded slot (masked everywhere) must not leak into present agents.
    rng = np.random.default_rng(0)
    noisy = eqx.tree_at(
        lambda s: (s.history, s.states, s.u, s.u_des),
        sample,
        (
            sample.history.at[:, 3].set(jnp.asarray(rng.normal(size=(4, 6)) * 50, jnp.float32)),
            sample.states.at[3].set(jnp.asarray([1.0, 2.0, 3.0, 4.0])),
            sample.u.at[3].set(jnp.asarray([9.0, -9.0])),
            sample.u_des.at[3].set(jnp.asarray([7.0, 7.0])),
        ),
    )
    out_noisy = predict(noisy)
    for key in out:
        np.testing.assert_allclose(np.asarray(out_noisy[key])[:3], np.asarray(out[key])[:3], atol=1e-6, err_msg=key)
    np.testing.assert_array_equal(np.asarray(out_noisy["u_hat"])[3], 0.0)
    # Same present agents with the padded slot removed altogether (N = 3): same outputs.
    small = jax.tree_util.tree_map(lambda x: x, _permute(sample, np.array([0, 1, 2])))
    out_small = predict(small)
    for key in out:
        np.testing.assert_allclose(np.asarray(out_small[key]), np.asarray(out[key])[:3], atol=2e-5, err_msg=key)


def _overfit_data():
    """8 scenes, 3 of 4 slots present, agent 1 unobserved for the first two history steps in half the scenes."""
    data = synthetic_scene_samples(3, 8, n_agents=4, history=4, horizon=4, n_present=3)
    mask = data.history_mask.copy()
    mask[:4, :2, 1] = False
    return eqx.tree_at(lambda s: s.history_mask, data, mask)


def _overfit(tmp_path, epochs):
    data = _overfit_data()
    config = dataclasses.replace(TINY, sigma=0.1)
    training = TransformerTrainConfig(batch_size=8, learning_rate=1e-2, epochs=epochs, beta_max=0.0)
    return data, train_transformer(config, training, data, tmp_path / "run", progress=False)


@pytest.fixture(scope="module")
def overfitted(tmp_path_factory):
    return _overfit(tmp_path_factory.mktemp("overfit"), epochs=12)


@pytest.mark.slow  # 12 epochs of training (issue 33)
def test_tiny_dataset_is_overfitted_through_the_filter(overfitted):
    data, result = overfitted
    first, last = result.history[0]["mse"], result.history[-1]["mse"]
    u_var = float(np.mean(data.u[data.present] ** 2))
    # Initial gammas (~0) leave u near 0, far from u_des; the fit must reach a small fraction of the control
    # energy. Padded slots and late-entering agents must not give a single non-finite loss or gradient.
    assert result.bad_steps == 0
    assert last < 0.05 * u_var, (first, last, u_var)
    assert last < 0.2 * first
    leaves = jax.tree_util.tree_leaves(eqx.filter(result.model, eqx.is_inexact_array))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    assert (result.run_dir / "model.json").exists()


@pytest.mark.slow
def test_long_overfit_reaches_the_noise_floor(tmp_path):
    data, result = _overfit(tmp_path, epochs=80)
    u_var = float(np.mean(data.u[data.present] ** 2))
    assert result.bad_steps == 0
    assert result.history[-1]["mse"] < 0.005 * u_var, (result.history[-1]["mse"], u_var)


def test_absent_agents_and_unobserved_steps_give_finite_samples(model):
    sample = _scene(2, n_agents=4, n_present=2)
    # Agent 1 enters late: unobserved for the first three steps (its query rows only see themselves).
    sample = eqx.tree_at(lambda s: s.history_mask, sample, sample.history_mask.at[:3, 1].set(False))
    pred = eqx.filter_jit(lambda m, s, k: m.sample(k, s, 3))(model, sample, jax.random.PRNGKey(1))
    u, gamma = pred.u_hat, pred.gamma
    assert u.shape == (3, 4, 2) and gamma.shape == (3, 4)
    assert np.all(np.isfinite(np.asarray(u))) and np.all(np.isfinite(np.asarray(gamma)))
    assert np.all(np.asarray(u)[:, 2:] == 0.0)


def test_learned_sigma_and_output_bias(model):
    config = dataclasses.replace(TINY, learn_sigma=True, sigma=0.3)
    m = TransformerCVAE(config, jax.random.PRNGKey(0), output_bias=10.0)
    np.testing.assert_allclose(np.asarray(m.sigma()), 0.3, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(m.output_head.layers[-1].bias), 10.0)
    shifted = eqx.tree_at(lambda x: x.log_sigma, model, model.log_sigma + 1.0)
    np.testing.assert_allclose(np.asarray(shifted.sigma()), TINY.sigma)  # fixed sigma ignores the parameter
    learned = eqx.tree_at(lambda x: x.log_sigma, m, m.log_sigma - 50.0)
    assert float(learned.sigma().min()) > 0.0  # floored, never 0


def test_config_validation_and_checkpoint_roundtrip(tmp_path, model):
    with pytest.raises(ValueError, match="activation"):
        TransformerCVAEConfig(activation="relu")
    with pytest.raises(ValueError, match="divisible"):
        TransformerCVAEConfig(embed=10, n_heads=4)
    with pytest.raises(ValueError, match="unknown"):
        TransformerCVAEConfig.from_dict({"bogus": 1})
    assert TransformerCVAEConfig.from_dict(TINY.to_dict()) == TINY
    paper = TransformerCVAEConfig()
    assert (paper.n_layers, paper.n_heads, paper.embed, paper.hidden, paper.latent) == (4, 8, 64, 256, 32)
    assert paper.history_steps == 30
    schedule = TransformerTrainConfig()
    assert (schedule.batch_size, schedule.learning_rate, schedule.epochs) == (32, 1e-3, 100)
    save_model(tmp_path / "model", model)
    loaded = load_model(tmp_path / "model")
    assert loaded.config == model.config
    for a, b in zip(jax.tree_util.tree_leaves(model), jax.tree_util.tree_leaves(loaded)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
