"""Gamma activations: the convexity floor, masked softmax, names."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resp_env.activations import ABSENT_GAMMA, ACTIVATIONS, apply_activation, convexity_floor

BETA1, MARGIN = 0.1, 1e-2


@pytest.mark.parametrize("name", ACTIVATIONS)
def test_every_activation_respects_the_floor_and_has_gradients(name):
    raw = jnp.linspace(-10.0, 10.0, 41)
    present = jnp.ones(41, bool)
    gamma = apply_activation(name, raw, present, BETA1, MARGIN)
    assert np.all(np.asarray(gamma) >= convexity_floor(BETA1, MARGIN) - 1e-7)
    grad = jax.grad(lambda r: jnp.sum(apply_activation(name, r, present, BETA1, MARGIN)))(raw)
    assert np.all(np.isfinite(np.asarray(grad)))


def test_softmax_masks_absent_agents():
    raw = jnp.array([[0.5, 2.0, -1.0, 100.0]])
    present = jnp.array([[True, True, True, False]])
    gamma = apply_activation("softmax", raw, present, BETA1, MARGIN)
    np.testing.assert_allclose(float(gamma[0, :3].sum()), 1.0, rtol=1e-6)
    assert float(gamma[0, 3]) == ABSENT_GAMMA
    changed = apply_activation("softmax", raw.at[0, 3].set(-50.0), present, BETA1, MARGIN)
    np.testing.assert_allclose(np.asarray(changed[0, :3]), np.asarray(gamma[0, :3]), rtol=1e-6)


def test_clips_and_unknown_name():
    raw = jnp.array([-3.0, 0.5])
    present = jnp.ones(2, bool)
    np.testing.assert_allclose(apply_activation("clip0", raw, present, BETA1, MARGIN), [0.0, 0.5])
    np.testing.assert_allclose(apply_activation("clip_neg_beta", raw, present, BETA1, MARGIN), [-BETA1 + MARGIN, 0.5])
    np.testing.assert_allclose(apply_activation("none", jnp.array([3.0]), jnp.ones(1, bool), BETA1, MARGIN), [3.0], rtol=1e-6)
    # exp: log gamma ~ raw near 0, softly bounded below 12 in magnitude (gradient never zero)
    raw_log = jnp.array([np.log(2.0), 40.0])
    np.testing.assert_allclose(apply_activation("exp", raw_log, present, BETA1, MARGIN),
                               np.exp(12 * np.tanh(np.asarray(raw_log) / 12)), rtol=1e-5)
    np.testing.assert_allclose(float(apply_activation("exp", raw_log, present, BETA1, MARGIN)[0]), 2.0, rtol=2e-3)
    assert float(jax.grad(lambda r: apply_activation("exp", r, jnp.ones(1, bool), BETA1, MARGIN)[0])(jnp.array([40.0]))[0]) > 0
    with pytest.raises(ValueError, match="unknown gamma activation"):
        apply_activation("relu", raw, present, BETA1, MARGIN)
