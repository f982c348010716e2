"""Autoregressive rollouts: history rebuilt each step, u_des recomputed, model rollouts finite and shaped."""

import jax
import numpy as np

from agents.transformer_cvae import TransformerCVAE, TransformerCVAEConfig
from training.transformer.rollout import RolloutConfig, follow_desired, model_policy, rollout_batch
from training.transformer.train import synthetic_scene_samples
from resp_env.desired import DesiredPolicy


def test_following_constant_acceleration_reproduces_the_future():
    # Recent acceleration is recomputed from the rolled-out history each step; on constant-acceleration agents
    # it stays the true one, so following u_des is exact.
    s = synthetic_scene_samples(0, 4, n_agents=3, history=4, horizon=12, n_present=2)
    pred = follow_desired(s, 12, RolloutConfig(desired=DesiredPolicy("constant_acceleration")))
    assert pred.shape == (4, 1, 12, 3, 2)
    np.testing.assert_allclose(pred[:, 0][s.future_mask], s.future[s.future_mask], atol=1e-3)
    np.testing.assert_array_equal(pred[:, 0, :, 2], 0.0)  # absent agents stay absent
    # Constant velocity as the desired policy drifts by a t^2 / 2 instead.
    cv = follow_desired(s, 12, RolloutConfig(desired=DesiredPolicy("constant_velocity")))
    t = 0.1 * np.arange(1, 13)[None, :, None, None]
    np.testing.assert_allclose((s.future - cv[:, 0])[:, :, :2], (0.5 * s.desired.recent_accel[:, None] * t**2)[:, :, :2], atol=1e-3)


def test_model_rollout_shapes_and_sample_diversity():
    s = synthetic_scene_samples(1, 3, n_agents=3, history=4, horizon=5)
    config = TransformerCVAEConfig(n_layers=1, n_heads=2, embed=8, hidden=16, latent=4, history_steps=4,
                                   direct_u=True, desired="constant_acceleration")
    model = TransformerCVAE(config, jax.random.PRNGKey(0))
    pos, gamma = rollout_batch(model_policy(model), s, jax.random.PRNGKey(0), 5, 4, RolloutConfig(), chunk=2)
    assert pos.shape == (3, 4, 5, 3, 2) and gamma.shape == (3, 4, 5, 3)
    assert np.all(np.isfinite(pos))
    assert np.std(pos[:, :, -1], axis=1).max() > 0  # z is redrawn: samples differ
