"""The dense qpax reference solver on the two-agent, one-active-pair closed form (test_filter.py covers the
structured default)."""

import jax
import jax.numpy as jnp
import numpy as np

from resp_env import FilterParams, responsibility_filter

X64 = True  # float64 for this module (tests/conftest.py)


def test_qpax_reference_matches_closed_form_and_inverse_weight_shares():
    params = FilterParams(solver="qpax")
    states = jnp.array([[0.0, 0.0, 2.0, 0.0], [4.0, 0.3, -2.0, 0.0]])
    gamma = jnp.array([0.8, 0.3])
    u_des = jnp.array([[0.5, 0.2], [-0.3, 0.1]])
    present, radii = jnp.ones(2, bool), jnp.full(2, 0.5)
    solve = jax.jit(responsibility_filter, static_argnums=5)
    res = solve(u_des, states, gamma, present, radii, params)
    structured = solve(u_des, states, gamma, present, radii, FilterParams())
    np.testing.assert_allclose(np.asarray(res.u), np.asarray(structured.u), atol=1e-6)
    assert bool(res.diagnostics.active_pairs[0]) and float(res.slack) > 0.0
    # Each agent's correction from the unconstrained optimum is proportional to 1 / w_k (NOTES closed form).
    w = np.asarray(gamma) + params.beta1
    correction = np.asarray(res.u) - np.asarray(gamma)[:, None] / w[:, None] * np.asarray(u_des)
    ratio = np.linalg.norm(correction[0]) / np.linalg.norm(correction[1])
    np.testing.assert_allclose(ratio, w[1] / w[0], rtol=1e-5)
