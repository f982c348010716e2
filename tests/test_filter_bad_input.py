"""Non-finite inputs: the affected scene reports ``converged = False``; the other scenes of the batch are untouched."""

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
    clean = _solve(*_batch())
    u_des, states, *rest = _batch()
    u_des[1, 0, 0] = np.nan
    states[2, 1, 0] = np.inf
    dirty = _solve(u_des, states, *rest)
    converged = np.asarray(dirty.diagnostics.converged)
    assert converged.tolist() == [True, False, False, True]
    np.testing.assert_array_equal(np.asarray(dirty.u)[[0, 3]], np.asarray(clean.u)[[0, 3]])
    assert np.all(np.isfinite(np.asarray(dirty.u)[[0, 3]]))
