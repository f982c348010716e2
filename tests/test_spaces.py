"""The action scale and spaces every face uses (``resp_env.spaces``) and the log-gamma colours of the frames."""

import numpy as np
import pytest

from resp_env.env_types import GAMMA_RANGE, EnvParams
from resp_env.render import SceneRenderer
from resp_env.spaces import action_of_gamma, action_space, env_actions, gamma_of_action

PARAMS = EnvParams()


def test_normalised_action_spans_the_supported_gamma_range_on_a_log_weight_scale():
    lo, hi = PARAMS.gamma_action_range
    beta1 = PARAMS.filter.beta1
    gamma = np.asarray(gamma_of_action(np.array([-1.0, 0.0, 1.0, -3.0, 3.0], np.float32), PARAMS))
    np.testing.assert_allclose(gamma[[0, 2]], [lo, hi], rtol=1e-5)
    np.testing.assert_allclose(gamma[1] + beta1, np.sqrt((lo + beta1) * (hi + beta1)), rtol=1e-5)  # the midpoint
    np.testing.assert_allclose(gamma[3:], [lo, hi], rtol=1e-5)  # clipped into the box
    # Equal steps of the action are equal ratios of the filter weight gamma + beta1.
    a = np.linspace(-1, 1, 9, dtype=np.float32)
    weights = np.asarray(gamma_of_action(a, PARAMS)) + beta1
    np.testing.assert_allclose(weights[1:] / weights[:-1], weights[1] / weights[0], rtol=1e-4)
    g = np.array([-0.05, 0.5, 1.0, 30.0], np.float32)
    np.testing.assert_allclose(np.asarray(gamma_of_action(action_of_gamma(g, PARAMS), PARAMS)), g, rtol=1e-4)


def test_spaces_per_scale_and_mode():
    assert action_space(PARAMS).shape == (1,) and action_space(PARAMS).low[0] == -1.0
    raw = action_space(PARAMS, "gamma", (6,))
    assert raw.shape == (6,) and (raw.low[0], raw.high[0]) == GAMMA_RANGE
    control = EnvParams(action_mode="control")
    assert action_space(control, lead=(6,)).shape == (6, 2)
    np.testing.assert_allclose(np.asarray(env_actions(np.array([[0.5, -1.0]]), control, "normalised")),
                               [[0.5 * control.filter.u_max, -control.filter.u_max]])
    with pytest.raises(ValueError, match="action_scale"):
        action_space(PARAMS, "log")


def test_frames_colour_gamma_on_a_log_scale_with_a_colorbar():
    renderer = SceneRenderer((-10, 10, -10, 10), gamma_range=GAMMA_RANGE, offset=PARAMS.filter.beta1)
    half, one, ten = renderer.colour_value(np.array([0.5, 1.0, 10.0]))
    # On the old linear scale over [-0.09, 1e4] gammas 0.5 and 1 were 5e-5 of the colour map apart.
    assert one - half > 0.04 and ten - one > 0.15
    assert len(renderer.figure.axes) == 2  # the scene and the colorbar
