"""Non-finite inputs: the affected scene reports ``converged = False``; the other scenes of the batch are untouched."""

import compile_stats  # tests/compile_stats.py (installed by tests/conftest.py)
import jax.numpy as jnp
import numpy as np

from resp_env import FilterParams, batched_filter


def _batch(seed=0, n_scenes=4, n_agents=3):
    rng = np.random.default_rng(seed)
    states = rng.normal(size=(n_scenes, n_agents, 4)) * 3.0
    u_des = rng.normal(size=(n_scenes, n_agents, 2))
    gamma = np.full((n_scenes, n_agents), 0.5)
    present = np.ones((n_scenes, n_agents), bool)
    radii = np.full((n_scenes, n_agents), 0.3)
    upper = np.full((n_scenes, n_agents, 2), 5.0)
    return u_des, states, gamma, present, radii, -upper, upper


def _solve(u_des, states, gamma, present, radii, lower, upper):
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return batched_filter(f32(u_des), f32(states), f32(gamma), jnp.asarray(present), f32(radii), FilterParams(),
                          f32(lower), f32(upper))


def test_nan_and_inf_inputs_are_flagged_and_stay_in_their_scene():
    programs_before = compile_stats.STATS.per_test[compile_stats.STATS.current]["programs"]
    clean = _solve(*_batch())
    # An eager call is one compiled filter program (resp_env.filter.filter_scene is jitted) plus the input
    # conversions, not the hundreds of op-by-op programs the solver's loops made outside a trace (234 before).
    assert compile_stats.STATS.per_test[compile_stats.STATS.current]["programs"] - programs_before <= 12
    u_des, states, *rest = _batch()
    u_des[1, 0, 0] = np.nan
    states[2, 1, 0] = np.inf
    dirty = _solve(u_des, states, *rest)
    converged = np.asarray(dirty.diagnostics.converged)
    assert converged.tolist() == [True, False, False, True]
    np.testing.assert_array_equal(np.asarray(dirty.u)[[0, 3]], np.asarray(clean.u)[[0, 3]])
    assert np.all(np.isfinite(np.asarray(dirty.u)[[0, 3]]))


def test_nan_scene_leaves_batch_gradients_finite_and_its_own_zero():
    """Issue 18 item 3: one scene with a NaN u_des must not poison a shared-parameter update. Every gradient is
    finite; the failed scene's are exactly zero (its fallback carries no gradient) and its loss is masked."""
    import jax

    u_des, states, gamma, present, radii, lower, upper = _batch()
    u_des[1, 0, 0] = np.nan
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731

    def loss(log_gamma, states, u_des):
        res = batched_filter(u_des, states, jnp.exp(log_gamma), jnp.asarray(present), f32(radii), FilterParams(),
                             f32(lower), f32(upper))
        per_scene = jnp.sum(res.u**2, axis=(1, 2))
        return jnp.sum(jnp.where(res.diagnostics.converged, per_scene, 0.0)), res.diagnostics.converged

    grads, converged = jax.grad(loss, argnums=(0, 1, 2), has_aux=True)(f32(np.log(gamma)), f32(states), f32(u_des))
    assert np.asarray(converged).tolist() == [True, False, True, True]
    for g in grads:
        g = np.asarray(g)
        assert np.all(np.isfinite(g))
        np.testing.assert_array_equal(g[1], 0.0)
    assert np.any(np.asarray(grads[0])[[0, 2, 3]] != 0.0)
