"""Double-integrator dynamics: exact zero-order hold, inverse, bounds, rollout."""

import jax.numpy as jnp
import numpy as np

from resp_env.dynamics import DEFAULT_DT, clip_control, control_from_states, rollout, step

X64 = True  # float64 for this module (tests/conftest.py)


def test_step_control_round_trip_and_batching():
    rng = np.random.default_rng(0)
    states = jnp.asarray(rng.normal(size=(5, 3, 4)))
    controls = jnp.asarray(rng.normal(size=(5, 3, 2)))
    nxt = step(states, controls)
    assert nxt.shape == (5, 3, 4)
    np.testing.assert_allclose(control_from_states(states, nxt), controls, atol=1e-12)


def test_zero_order_hold_is_exact():
    state = jnp.array([1.0, -2.0, 0.5, 0.3])
    u = jnp.array([0.7, -1.1])
    fine = np.asarray(state, np.float64)
    h = DEFAULT_DT / 1000
    for _ in range(1000):  # midpoint rule is exact for constant acceleration
        vel_mid = fine[2:] + 0.5 * h * np.asarray(u)
        fine = np.concatenate([fine[:2] + h * vel_mid, fine[2:] + h * np.asarray(u)])
    np.testing.assert_allclose(step(state, u), fine, atol=1e-10)


def test_clip_and_rollout():
    lower, upper = jnp.array([-1.0, -0.5]), jnp.array([2.0, 0.5])
    np.testing.assert_allclose(clip_control(jnp.array([3.0, -3.0]), lower, upper), [2.0, -0.5])
    controls = jnp.ones((4, 2, 2))
    states = rollout(jnp.zeros((2, 4)), controls)
    assert states.shape == (4, 2, 4)
    np.testing.assert_allclose(states[-1], step(step(step(step(jnp.zeros((2, 4)), controls[0]), controls[1]), controls[2]), controls[3]))
