"""The responsibility_no_filter ablation: same weights and gamma draw, u = gamma / (gamma + beta1) u_des; equal
to the filtered model where no constraint binds."""

import dataclasses
import jax
import jax.numpy as jnp
import numpy as np

from agents.transformer_cvae import TRANSFORMER_FILTER, TransformerCVAE, TransformerCVAEConfig
from training.transformer.rollout import model_no_filter_policy, model_policy
from training.transformer.train import synthetic_scene_samples


def test_no_filter_policy_is_the_unconstrained_optimum():
    cone = dataclasses.replace(TRANSFORMER_FILTER.cbf, kind="collision_cone_horizon")
    config = TransformerCVAEConfig.quick(activation="exp", desired="constant_acceleration",
                                         filter=dataclasses.replace(TRANSFORMER_FILTER, cbf=cone))
    model = TransformerCVAE(config, jax.random.PRNGKey(0), output_bias=1.0)
    samples = synthetic_scene_samples(3, 2, n_agents=3, history=10, horizon=5)
    sample = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), samples)
    key = jax.random.PRNGKey(1)
    u_nf, gamma_nf = jax.jit(model_no_filter_policy(model))(sample, key)
    u_f, gamma_f = jax.jit(model_policy(model))(sample, key)
    beta1 = model.filter_params.beta1
    expected = np.asarray(gamma_nf)[:, None] / (np.asarray(gamma_nf)[:, None] + beta1) * np.asarray(sample.u_des)
    np.testing.assert_allclose(np.asarray(u_nf), expected, rtol=1e-6, atol=1e-7)
    assert np.all(np.asarray(gamma_nf) > 0)
    # Lanes 6 m apart, parallel: no row binds, so the filter returns the same unconstrained optimum (same z draw).
    np.testing.assert_allclose(np.asarray(gamma_f), np.asarray(gamma_nf), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(u_f), np.asarray(u_nf), atol=2e-3)
