"""The generic training loop (NaN guard, resume, run folder) and a short CVAE training run."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.mlp_cvae import MLPCVAE, MLPCVAEConfig
from resp_env.desired import DesiredContext
from resp_env.sample import SceneSample
from training.data.corridor import generate_corridor, to_scene_samples
from training.synthetic.evaluate import EvalConfig, evaluate_synthetic, w1_empirical, w1_to_cdf
from training.losses import KLSchedule, gaussian_nll, make_elbo_loss
from training.train import TrainConfig, TrainingDiverged, train


def toy_samples(n=48, seed=0):
    """A SceneSample whose only informative field is ``states`` (enough for a loss on a toy model)."""
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n, 2, 4)).astype(np.float32)
    zeros2 = np.zeros((n, 2, 2), np.float32)
    return SceneSample(
        history=np.zeros((n, 1, 2, 6), np.float32), history_mask=np.ones((n, 1, 2), bool), states=states,
        present=np.ones((n, 2), bool), radii=np.ones((n, 2), np.float32), u=zeros2, u_des=zeros2,
        desired=DesiredContext(np.ones((n, 2), np.float32), np.zeros((n, 2), np.float32), zeros2,
                               np.zeros((n, 2), np.float32)),
        future=np.zeros((n, 1, 2, 2), np.float32), future_mask=np.ones((n, 1, 2), bool),
        gamma_true=np.zeros((n, 2), np.float32), gamma_known=np.zeros((n, 2), bool),
        ego_origin=np.zeros((n, 2), np.float32), ego_yaw=np.zeros(n, np.float32),
    )


def toy_loss(model, batch, key, step):
    target = jnp.sum(batch.states[:, 0, :], axis=-1, keepdims=True)
    pred = jax.vmap(model)(batch.states[:, 0, :])
    return jnp.mean((pred - target) ** 2), {"step_seen": step.astype(jnp.float32)}


def nan_every_other_step(model, batch, key, step):
    loss, aux = toy_loss(model, batch, key, step)
    return jnp.where(step % 2 == 1, jnp.nan, loss), aux


def toy_model():
    return eqx.nn.Linear(4, 1, key=jax.random.PRNGKey(0))


def test_loss_falls_and_run_folder_is_complete(tmp_path):
    result = train(toy_model(), toy_loss, toy_samples(), TrainConfig(epochs=6, batch_size=16, learning_rate=3e-2,
                                                                      progress=False), tmp_path)
    losses = [row["loss"] for row in result.history]
    assert losses[-1] < 0.5 * losses[0]
    assert result.steps == 18 and result.bad_steps == 0
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["train"]["epochs"] == 6 and config["train"]["seed"] == 0 and config["n_train"] == 48
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == list(range(1, 7))
    assert (tmp_path / "loss.png").stat().st_size > 0


def test_nan_guard_skips_bad_steps_and_aborts_after_the_limit(tmp_path):
    config = TrainConfig(epochs=2, batch_size=16, learning_rate=1e-2, max_bad_steps=10, progress=False)
    result = train(toy_model(), nan_every_other_step, toy_samples(), config, tmp_path / "ok")
    assert result.bad_steps == 3  # steps 1, 3, 5 of 6
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree.leaves(result.model))
    with pytest.raises(TrainingDiverged, match="non-finite"):
        train(toy_model(), nan_every_other_step, toy_samples(), TrainConfig(epochs=4, batch_size=16, max_bad_steps=2,
                                                                           progress=False), tmp_path / "bad")


def test_resume_repeats_an_uninterrupted_run(tmp_path):
    base = dict(batch_size=16, learning_rate=1e-2, seed=5, progress=False)
    full = train(toy_model(), toy_loss, toy_samples(), TrainConfig(epochs=4, **base), tmp_path / "full")
    train(toy_model(), toy_loss, toy_samples(), TrainConfig(epochs=2, **base), tmp_path / "split")
    resumed = train(toy_model(), toy_loss, toy_samples(), TrainConfig(epochs=4, **base), tmp_path / "split", resume=True)
    assert resumed.steps == full.steps == 12
    for a, b in zip(jax.tree.leaves(full.model), jax.tree.leaves(resumed.model)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    with pytest.raises(ValueError, match="started with other settings: train.learning_rate"):
        train(toy_model(), toy_loss, toy_samples(), TrainConfig(epochs=4, **{**base, "learning_rate": 0.1}),
              tmp_path / "split", resume=True)
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        train(toy_model(), toy_loss, toy_samples(), TrainConfig(epochs=4, **base), tmp_path / "empty", resume=True)


@pytest.mark.parametrize("values", [{"epochs": 0}, {"batch_size": -1}, {"learning_rate": 0.0}, {"grad_clip": -1.0}])
def test_bad_train_config_is_rejected(values):
    with pytest.raises(ValueError):
        TrainConfig(**values)


def test_too_little_data_for_one_batch(tmp_path):
    with pytest.raises(ValueError, match="fewer than one batch"):
        train(toy_model(), toy_loss, toy_samples(8), TrainConfig(batch_size=16, progress=False), tmp_path)


def test_kl_schedules_and_nll():
    linear = KLSchedule("linear", beta_max=2.0, start=10, length=20)
    assert [float(linear.weight(s)) for s in (0, 10, 20, 30, 100)] == [0.0, 0.0, 1.0, 2.0, 2.0]
    sigmoid = KLSchedule("sigmoid", start=400, length=100)
    assert abs(float(sigmoid.weight(400)) - 0.5) < 1e-6
    with pytest.raises(ValueError, match="KL schedule must be"):
        KLSchedule("cosine")
    u, u_hat, sigma = jnp.ones((2, 2)), jnp.zeros((2, 2)), jnp.full((2, 2), 0.5)
    present = jnp.array([True, False])
    expected = 2 * (0.5 * 4.0 + np.log(0.5) + 0.5 * np.log(2 * np.pi))  # only agent 0, both axes
    np.testing.assert_allclose(float(gaussian_nll(u, u_hat, sigma, present)), expected, rtol=1e-6)


def test_wasserstein_helpers():
    rng = np.random.default_rng(0)
    a = rng.normal(size=4000)
    assert abs(w1_empirical(a, a + 0.3) - 0.3) < 1e-9  # a shift moves every quantile by 0.3
    grid = np.linspace(-6, 6, 2001)
    from scipy.stats import norm

    assert w1_to_cdf(a, grid, norm.cdf(grid)) < 0.05
    assert abs(w1_to_cdf(a, grid, norm.cdf(grid - 1.0)) - 1.0) < 0.05


# Slow marker (issue 33): a short CVAE training through the filter (about 135 s);
# test_loss_falls_and_run_folder_is_complete stays; assertions unchanged.
@pytest.mark.slow
def test_short_cvae_training_lowers_the_loss_and_keeps_both_modes(tmp_path):
    train_set = to_scene_samples(generate_corridor(1024, seed=0, progress=False))
    test_set = to_scene_samples(generate_corridor(192, seed=1, progress=False))
    model = MLPCVAE(MLPCVAEConfig(), jax.random.PRNGKey(0))
    config = TrainConfig(epochs=8, batch_size=32, progress=False)
    result = train(model, make_elbo_loss(KLSchedule("linear", length=64)), train_set, config, tmp_path)
    assert result.history[-1]["loss"] < result.history[0]["loss"] - 1.0
    metrics = evaluate_synthetic(result.model, test_set, config=EvalConfig(n_bins=3, samples_per_scene=4)).metrics
    assert all(0.3 <= m <= 0.7 for m in metrics["mode_mass"]), metrics["mode_mass"]
    assert (tmp_path / "model.eqx").exists() and (tmp_path / "model.json").exists()


@pytest.mark.slow
def test_default_demo_meets_the_synthetic_targets(tmp_path):
    from training.synthetic.experiment import DemoConfig, run_demo

    metrics = run_demo(tmp_path, DemoConfig(progress=False))
    assert metrics["gamma_w1_mean"] <= 0.05, metrics["per_bin"]
    assert all(0.45 <= m <= 0.55 for m in metrics["mode_mass"]), metrics["mode_mass"]
    assert metrics["u_w1"] < 0.05
