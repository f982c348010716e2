"""The filter's supported envelope in float32 (JAX's default): scale-free weights, the gamma range, no pair rows,
non-finite inputs in a large batch, huge desired controls. The float64 property suite against Clarabel is
``test_filter_properties.py``."""

import jax
import jax.numpy as jnp
import numpy as np

from resp_env import FilterParams, batched_filter, responsibility_filter
from resp_env.env_types import GAMMA_RANGE

solve = jax.jit(responsibility_filter, static_argnums=5)
F32 = jnp.float32


def _two(gamma, u_des=((0.5, 0.2), (-0.3, 0.1)), states=((0.0, 0.0, 2.0, 0.0), (4.0, 0.3, -2.0, 0.0))):
    return (jnp.asarray(u_des, F32), jnp.asarray(states, F32), jnp.asarray(gamma, F32), jnp.ones(2, bool),
            jnp.full(2, 0.5, F32))


def _row_values(res, args, params=FilterParams()):
    from resp_env.filter import FilterInputs, build_qp
    from resp_env.filter import pair_values

    qp, _ = build_qp(FilterInputs(*args), params)
    return np.asarray(pair_values(qp, res.u))


def test_declared_gamma_range_is_the_filter_range():
    params = FilterParams()
    assert GAMMA_RANGE == params.gamma_range == (-0.09, 1e4)
    res = solve(*_two([1e6, -1.0]), params)
    assert np.asarray(res.diagnostics.gamma_clamped).tolist() == [True, True]
    clipped = solve(*_two(list(GAMMA_RANGE[::-1])), params)
    np.testing.assert_allclose(np.asarray(res.u), np.asarray(clipped.u), atol=1e-6)


def test_solution_is_independent_of_the_weights_scale():
    # With beta1 = 0 the objective's weights are gamma alone: scaling every gamma changes nothing.
    params = FilterParams(beta1=0.0, gamma_margin=1e-3, objective="constraint_only")
    base = solve(*_two([0.8, 0.3]), params)
    assert float(base.slack) > 0 and bool(base.diagnostics.active_pairs[0])
    for scale in (1e-2, 1e3):
        scaled = solve(*_two([0.8 * scale, 0.3 * scale]), params)
        np.testing.assert_allclose(np.asarray(scaled.u), np.asarray(base.u), atol=1e-5)
        np.testing.assert_allclose(float(scaled.slack), float(base.slack), atol=1e-6)


def test_slack_stays_a_last_resort_at_large_gamma():
    # Head-on at 4 m/s: braking within the box suffices, so the slack only absorbs ~1/beta2 of the correction
    # at every gamma of the range (it was ~1 m/s^2 at gamma 1e3 with an unnormalised beta2).
    for g in (1.0, 1e2, 1e3, 1e4):
        args = _two([g, g])
        res = solve(*args, FilterParams())
        assert bool(res.diagnostics.converged)
        assert float(res.slack) < 5e-3, g
        assert np.all(_row_values(res, args) + float(res.slack) >= -1e-4)


def test_no_pairs_return_the_clipped_desired_control():
    params = FilterParams()
    u_des = jnp.asarray([[30.0, -0.4]], F32)
    gamma = jnp.asarray([2.0], F32)
    one = solve(u_des, jnp.zeros((1, 4), F32), gamma, jnp.ones(1, bool), jnp.full(1, 0.5, F32), params)
    expected = np.clip(2.0 / 2.1 * np.asarray(u_des), -params.u_max, params.u_max)
    np.testing.assert_allclose(np.asarray(one.u), expected, rtol=1e-6)
    assert bool(one.diagnostics.converged) and float(one.slack) == 0.0 and not bool(one.diagnostics.fallback)
    # No agent present, and only one agent present among padded slots on top of it.
    u2, s2, g2, _, r2 = _two([1.0, 1.0], u_des=((30.0, -0.4), (1.0, 1.0)), states=((0, 0, 2, 0), (0, 0, 2, 0)))
    none = solve(u2, s2, g2, jnp.zeros(2, bool), r2, params)
    np.testing.assert_array_equal(np.asarray(none.u), 0.0)
    assert bool(none.diagnostics.converged)
    lone = solve(u2, s2, jnp.asarray([2.0, 1.0], F32), jnp.asarray([True, False]), r2, params)
    np.testing.assert_allclose(np.asarray(lone.u)[0], expected[0], rtol=1e-5)
    assert bool(lone.diagnostics.converged)


def test_huge_desired_controls_stay_in_the_box():
    res = solve(*_two([1.0, 1.0], u_des=((1e3, 0.0), (-1e3, 0.0))), FilterParams())
    assert bool(res.diagnostics.converged)
    assert np.all(np.abs(np.asarray(res.u)) <= 5.0 + 1e-5)


def test_non_finite_scene_in_a_large_batch_is_flagged_and_falls_back():
    rng = np.random.default_rng(5)
    n_scenes, n_agents = 500, 6
    pos = rng.uniform(-4, 4, (n_scenes, n_agents, 2))
    states = np.concatenate([pos, -0.5 * pos], -1).astype(np.float32)
    u_des = rng.normal(size=(n_scenes, n_agents, 2)).astype(np.float32)
    states[123, 2, 1] = np.nan
    u_des[321, 0, 0] = np.inf
    gamma = np.full((n_scenes, n_agents), 0.5, np.float32)
    res = jax.jit(batched_filter)(jnp.asarray(u_des), jnp.asarray(states), jnp.asarray(gamma),
                                  jnp.ones((n_scenes, n_agents), bool), jnp.full((n_scenes, n_agents), 0.3, F32))
    d = res.diagnostics
    bad = np.zeros(n_scenes, bool)
    bad[[123, 321]] = True
    np.testing.assert_array_equal(np.asarray(d.converged)[bad], False)
    np.testing.assert_array_equal(np.asarray(d.fallback)[bad], True)
    assert np.all(np.isinf(np.asarray(d.relative_residual)[bad]))
    assert np.asarray(d.converged)[~bad].mean() > 0.99
    assert np.all(np.isfinite(np.asarray(res.u))) and np.all(np.abs(np.asarray(res.u)) <= 5.0 + 1e-5)
