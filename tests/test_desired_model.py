"""The ego-only learned desired policy: it starts as constant acceleration, ignores neighbours, trains on the
free-motion rollout loss, and plugs in as ``learned:RUN`` wherever a desired policy is chosen."""

import jax
import jax.numpy as jnp
import numpy as np

from agents.desired_model import DesiredModel, DesiredModelConfig
from training.data.loading import with_desired
from training.transformer.rollout import RolloutConfig, follow_desired
from agents.desired_model import desired_policy, desired_u_of_samples
from resp_env.desired import LEARNED, DesiredPolicy
from training.train_desired import free_motion_ade, train_desired
from training.transformer.train import synthetic_scene_samples

CONFIG = DesiredModelConfig(history_steps=6, hidden=16, depth=1, rollout_horizon=5, batch_size=8, max_steps=6)


def test_untrained_model_is_constant_acceleration_and_ego_only():
    samples = synthetic_scene_samples(0, 4, n_agents=3, history=8, horizon=5)
    model = DesiredModel(CONFIG, jax.random.PRNGKey(0))
    u = desired_u_of_samples(DesiredPolicy(LEARNED, learned=model), samples)
    np.testing.assert_allclose(u, samples.desired.recent_accel, atol=1e-5)
    # Constant-acceleration agents: the free rollout of the untrained model reproduces their future.
    one = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), samples)
    total, count = free_motion_ade(model, one, 5)
    assert int(count) == 15 and float(total) / int(count) < 1e-3
    # Ego-only: a trained-looking (random last layer) model's output for agent 0 ignores the others.
    noisy = jax.tree_util.tree_map(lambda x: x + 0.1 if eqx_inexact(x) else x, model)
    moved = jax.tree_util.tree_map(lambda x: x, one)
    hist = np.asarray(one.history).copy()
    hist[:, 1:, 1:3] += 5.0
    a = noisy(one.history, one.history_mask, one.desired.recent_accel)
    b = noisy(jnp.asarray(hist), moved.history_mask, moved.desired.recent_accel)
    np.testing.assert_allclose(np.asarray(a[0]), np.asarray(b[0]), atol=1e-6)


def eqx_inexact(x):
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating)


def test_training_reduces_the_loss_and_plugs_in_as_learned_run(tmp_path):
    samples = synthetic_scene_samples(1, 32, n_agents=2, history=8, horizon=5)
    # Every agent's future lags constant acceleration by 0.5 * 1 m/s^2 * t^2 along x (a learnable bias).
    t = (np.arange(1, 6) * 0.1)[None, :, None]
    future = samples.future.copy()
    future[..., 0] -= (0.5 * t**2).astype(np.float32)
    samples = samples.__class__(**{**samples.__dict__, "future": future})
    config = DesiredModelConfig(**{**CONFIG.to_dict(), "learning_rate": 1e-2, "max_steps": 16})
    result = train_desired(config, samples, tmp_path / "des", progress=False)
    assert (tmp_path / "des" / "model.json").exists() and result.steps == config.max_steps
    losses = [h["loss"] for h in result.history if "loss" in h]
    assert losses[-1] < losses[0]
    name = f"learned:{tmp_path / 'des'}"
    relabelled = with_desired(samples, desired_policy(name))
    direct = desired_u_of_samples(DesiredPolicy(LEARNED, learned=result.model), samples)
    np.testing.assert_allclose(relabelled.u_des, direct, atol=1e-6)
    pred = follow_desired(samples, 5, RolloutConfig(desired=desired_policy(name)))
    assert pred.shape == (32, 1, 5, 2, 2) and np.isfinite(pred).all()
