"""Kinematic baselines against closed forms."""

import numpy as np
import pytest

from training.transformer.baselines import kinematic_prediction
from training.transformer.train import synthetic_scene_samples


def test_constant_acceleration_reproduces_constant_acceleration_agents():
    s = synthetic_scene_samples(0, 3, n_agents=3, history=4, horizon=5)
    pred = kinematic_prediction("constant_acceleration", s, 5)
    np.testing.assert_allclose(pred[:, 0], s.future, atol=1e-4)
    cv = kinematic_prediction("constant_velocity", s, 5)
    t = 0.1 * np.arange(1, 6)[None, :, None, None]
    np.testing.assert_allclose(s.future - cv[:, 0], 0.5 * s.desired.recent_accel[:, None] * t**2, atol=1e-4)


def test_constant_turn_rate_follows_a_circle_and_reduces_to_a_line():
    s = synthetic_scene_samples(1, 1, n_agents=2, history=4, horizon=20)
    states = s.states.copy()
    states[0, 0] = [0.0, 0.0, 5.0, 0.0]
    yaw = s.desired.yaw_rate.copy()
    yaw[0, 0] = 0.5
    yaw[0, 1] = 0.0
    import equinox as eqx

    s = eqx.tree_at(lambda x: (x.states, x.desired.yaw_rate), s, (states, yaw))
    pred = kinematic_prediction("constant_turn_rate", s, 20)[0, 0]
    radius = 5.0 / 0.5
    # Circle centred at (0, R): distance to the centre stays R; speed along the arc is 5 m/s.
    np.testing.assert_allclose(np.linalg.norm(pred[:, 0] - [0.0, radius], axis=-1), radius, rtol=1e-6)
    np.testing.assert_allclose(pred[:, 1], kinematic_prediction("constant_velocity", s, 20)[0, 0, :, 1], atol=1e-9)
    with pytest.raises(ValueError, match="unknown kinematic"):
        kinematic_prediction("bicycle", s, 3)
