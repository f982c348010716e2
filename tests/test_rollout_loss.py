"""The optional multi-step rollout training loss: finite, differentiable (through model, filter and dynamics),
and minimising it lowers the rollout displacement on a tiny set; the default loss is the plain ELBO."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from agents.transformer_cvae import TransformerCVAE, TransformerCVAEConfig
from training.losses import masked_displacement
from training.transformer.rollout import RolloutConfig
from training.transformer.train import RolloutLoss, TransformerTrainConfig, make_transformer_loss, synthetic_scene_samples
from resp_env.desired import DesiredPolicy

TINY = TransformerCVAEConfig(
    n_layers=1, n_heads=2, embed=8, hidden=16, latent=4, history_steps=4, activation="none",
    desired="constant_acceleration", learn_sigma=True,
)
HORIZON = 3


def test_masked_displacement_hand_computed():
    positions = jnp.array([[[3.0, 4.0], [0.0, 0.0]], [[1.0, 0.0], [9.0, 9.0]]])  # (H=2, N=2, 2)
    future = jnp.zeros_like(positions)
    mask = jnp.array([[True, True], [True, False]])
    total, count = masked_displacement(positions, future, mask)
    np.testing.assert_allclose(float(total), 5.0 + 1e-3 + 1.0, atol=1e-5)
    assert float(count) == 3.0


# Slow marker (issue 33): 12 optimiser steps through the model, the filter and the dynamics (about 140 s of
# compile); assertions unchanged.
@pytest.mark.slow
def test_rollout_loss_finite_differentiable_and_decreasing():
    # 3 of 4 slots present: the padded slot exercises the NaN-safe heading and filter gradients.
    data = jax.tree_util.tree_map(
        jnp.asarray, synthetic_scene_samples(1, 4, n_agents=4, history=4, horizon=HORIZON, n_present=3)
    )
    settings = RolloutLoss(weight=1.0, horizon=HORIZON, rollout=RolloutConfig(desired=DesiredPolicy("constant_acceleration")))
    loss_fn = make_transformer_loss(TINY, TransformerTrainConfig(), settings)
    elbo_fn = make_transformer_loss(TINY, TransformerTrainConfig())
    model = TransformerCVAE(TINY, jax.random.PRNGKey(0))
    key, step = jax.random.PRNGKey(1), jnp.asarray(0, jnp.int32)

    base, base_aux = elbo_fn(model, data, jax.random.split(key)[0], step)
    assert "rollout_ade" not in base_aux

    optimizer = optax.adam(3e-2)
    opt_state = optimizer.init(eqx.filter(model, eqx.is_inexact_array))

    @eqx.filter_jit
    def train_step(model, opt_state):
        (loss, aux), grads = eqx.filter_value_and_grad(loss_fn, has_aux=True)(model, data, key, step)
        updates, opt_state = optimizer.update(grads, opt_state, eqx.filter(model, eqx.is_inexact_array))
        return eqx.apply_updates(model, updates), opt_state, loss, aux, grads

    ades = []
    for i in range(12):
        model, opt_state, loss, aux, grads = train_step(model, opt_state)
        leaves = jax.tree.leaves(eqx.filter(grads, eqx.is_inexact_array))
        assert np.isfinite(float(loss)) and all(bool(jnp.all(jnp.isfinite(g))) for g in leaves)
        if i == 0:
            # The rollout term is added to the same ELBO draw (the key split is the ELBO's first half).
            np.testing.assert_allclose(float(loss), float(base) + float(aux["rollout_ade"]), rtol=1e-5)
            assert sum(float(jnp.sum(jnp.abs(g))) for g in leaves) > 0.0
        ades.append(float(aux["rollout_ade"]))
    # Initially gamma ~ 0: u ~ 0 (constant velocity) while the agents accelerate; the loss must pull u to u_des.
    assert ades[-1] < 0.5 * ades[0], ades


def test_rollout_loss_rejects_bad_settings():
    with pytest.raises(ValueError, match="desired"):
        make_transformer_loss(TINY, TransformerTrainConfig(), RolloutLoss(1.0, 2, RolloutConfig(desired=DesiredPolicy("linear_feedback"))))
    with pytest.raises(ValueError, match="horizon"):
        constant = RolloutConfig(desired=DesiredPolicy("constant_acceleration"))
        make_transformer_loss(TINY, TransformerTrainConfig(), RolloutLoss(1.0, 0, constant))
