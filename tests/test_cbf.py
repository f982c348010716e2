"""Pairwise CBF rows: the paper's G layout, the HOCBF formula, normalisation and inert padding."""

import jax.numpy as jnp
import numpy as np

from resp_env.cbf import CBFParams, dense_constraint_matrix, pair_indices, pair_rows

X64 = True  # float64 for this module (tests/conftest.py)


def _scene(n_agents, seed=0):
    rng = np.random.default_rng(seed)
    states = rng.normal(0.0, 3.0, (n_agents, 4))
    radii = rng.uniform(0.2, 0.6, n_agents)
    return jnp.asarray(states), jnp.asarray(radii)


def test_g_layout_equals_paper_dense_g():
    states, radii = _scene(4)
    rows = pair_rows(states, radii, jnp.ones(4, bool))
    g = np.asarray(dense_constraint_matrix(rows))
    expected = np.zeros((6, 8))
    for p, (i, j) in enumerate([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]):
        dp = np.asarray(states[i, :2] - states[j, :2])
        n = dp / np.linalg.norm(dp)
        expected[p, 2 * i : 2 * i + 2] = n
        expected[p, 2 * j : 2 * j + 2] = -n
    np.testing.assert_allclose(g, expected, atol=1e-12)
    ii, jj = pair_indices(4)
    assert list(zip(ii, jj)) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]


def test_rows_are_normalised_hocbf():
    params = CBFParams(a1=1.5, a2=0.7, margin=0.1)
    states, radii = _scene(3, seed=1)
    u = jnp.asarray(np.random.default_rng(2).normal(size=(3, 2)))
    rows = pair_rows(states, radii, jnp.ones(3, bool), params)
    for p, (i, j) in enumerate(zip(*pair_indices(3))):
        dp, dv = np.asarray(states[i, :2] - states[j, :2]), np.asarray(states[i, 2:] - states[j, 2:])
        r = float(radii[i] + radii[j]) + params.margin
        b = dp @ dp - r**2
        bd = 2 * dp @ dv
        bdd = 2 * dv @ dv + 2 * dp @ np.asarray(u[i] - u[j])
        condition = bdd + (params.a1 + params.a2) * bd + params.a1 * params.a2 * b
        row = float(rows.normal[p] @ (u[i] - u[j]) + rows.h[p])
        np.testing.assert_allclose(row, condition / (2 * np.linalg.norm(dp)), rtol=1e-10)
        np.testing.assert_allclose(np.linalg.norm(rows.normal[p]), 1.0, rtol=1e-12)
        np.testing.assert_array_equal(np.asarray(rows.coef_j[p]), -np.asarray(rows.coef_i[p]))  # a difference row
        np.testing.assert_allclose(float(rows.b[p]), b, rtol=1e-10)


def test_absent_pairs_are_inert_and_coincident_agents_finite():
    states, radii = _scene(4, seed=3)
    states = states.at[1].set(states[0])  # coincident agents 0 and 1
    present = jnp.array([True, True, False, True])
    rows = pair_rows(states, radii, present)
    assert np.all(np.isfinite(np.asarray(rows.h))) and np.all(np.isfinite(np.asarray(rows.normal)))
    absent = ~np.asarray(rows.present)
    assert absent.sum() == 3
    np.testing.assert_array_equal(np.asarray(rows.coef_i)[absent], 0.0)
    np.testing.assert_array_equal(np.asarray(rows.coef_j)[absent], 0.0)
    assert np.all(np.asarray(rows.h)[absent] > 0.0)
