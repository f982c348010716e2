"""Smoke checks of the filter's conventions (the full filter suite lives in test_filter.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resp_env import FilterParams, responsibility_filter

jax.config.update("jax_enable_x64", True)


@pytest.mark.parametrize("solver", ["qpax"])
def test_share_of_deviation_follows_inverse_weight(solver):
    params = FilterParams(solver=solver)
    states = jnp.array([[0.0, 0.0, 2.0, 0.0], [5.0, 0.1, -2.0, 0.0]])
    gamma = jnp.array([0.8, 0.2])
    res = responsibility_filter(jnp.zeros((2, 2)), states, gamma, jnp.array([True, True]), jnp.array([0.5, 0.5]), params)
    w = gamma + params.beta1
    # Each agent's correction is proportional to 1 / w_k (closed form of one active pair row).
    ratio = np.linalg.norm(res.u[0]) / np.linalg.norm(res.u[1])
    np.testing.assert_allclose(ratio, w[1] / w[0], rtol=1e-5)
