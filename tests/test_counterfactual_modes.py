"""Counterfactual modes and outcomes without a replay: the ratios of selfish / yielding under both objectives,
--gamma parsing, swaps, route projection and arrival times (eager NumPy / JAX, no compilation to speak of)."""

import jax.numpy as jnp
import numpy as np
import pytest

from resp_env.filter import FilterParams
from training.counterfactual.modes import (
    ABOVE,
    BELOW,
    GammaChange,
    apply_change,
    mode_setting,
    objective_of,
    parse_gamma,
)
from training.counterfactual.outcomes import arrival_time, delay, project_on_route

PAPER = objective_of(FilterParams())  # beta1 = 0.1
CONSTRAINT_ONLY = objective_of(FilterParams(beta1=0.0, objective="constraint_only"))


def _apply(gamma, change, objective, present=None):
    present = np.ones(len(gamma), bool) if present is None else present
    return np.asarray(apply_change(jnp.asarray(gamma, jnp.float32), jnp.asarray(present), change, objective))


def test_objectives_are_named_with_their_floors():
    assert PAPER.name == "paper" and PAPER.beta1 == 0.1 and PAPER.desired_floor == 0.0
    assert CONSTRAINT_ONLY.name == "constraint_only" and CONSTRAINT_ONLY.desired_floor == pytest.approx(0.01)
    assert "gamma < 0 drives against u_des" in PAPER.describe()
    oracle = FilterParams(beta1=1e-6, gamma_margin=1e-6, objective="constraint_only")  # the oracle's
    assert objective_of(oracle).name == "constraint_only"
    # The name is a field, never guessed from beta1; only a dict saved before the field existed gets it inferred.
    with pytest.raises(ValueError, match="constraint_only"):
        FilterParams(beta1=1e-6)
    with pytest.raises(ValueError, match="paper"):
        FilterParams(objective="constraint_only")
    legacy = {k: v for k, v in oracle.to_dict().items() if k != "objective"}
    assert FilterParams.from_dict(legacy) == oracle
    assert FilterParams.from_dict({"beta1": 0.1}).objective == "paper"


@pytest.mark.parametrize("objective", [PAPER, CONSTRAINT_ONLY], ids=["paper", "constraint_only"])
def test_selfish_and_yielding_are_weight_ratios_to_the_other_agents(objective):
    gamma = np.array([2330.0, 2100.0, 2500.0, 7.0, 1.0, 1.0])  # the model's scale, whatever it is
    present = np.array([True, True, True, True, False, False])
    base = GammaChange.identity(6)
    b1 = objective.beta1
    selfish = _apply(gamma, base.with_mode([0], ABOVE, 10.0), objective, present)
    assert selfish[0] == pytest.approx(10 * (2500 + b1) - b1, rel=1e-6)  # absent slots are no reference
    assert (selfish[0] > gamma[1:4]).all()
    np.testing.assert_array_equal(selfish[1:], gamma[1:])
    yielding = _apply(gamma, base.with_mode([2], BELOW, 10.0), objective, present)
    assert yielding[2] == pytest.approx((7 + b1) / 10 - b1, rel=1e-5)
    assert (yielding[2] < gamma[[0, 1, 3]]).all() and yielding[2] >= objective.desired_floor
    # Below the desired floor it stops: the yielding agent never drives against its desired control.
    small = _apply(np.array([0.05, 0.2, 0.3]), GammaChange.identity(3).with_mode([1], BELOW, 10.0), objective)
    assert small[1] == pytest.approx(max(objective.desired_floor, (0.05 + b1) / 10 - b1), abs=1e-7)
    # Two agents made selfish are each compared with the unchanged ones only (not with each other).
    both = _apply(gamma[:4], GammaChange.identity(4).with_mode([0, 1], ABOVE, 2.0), objective)
    assert both[0] == both[1] == pytest.approx(2 * (2500 + b1) - b1, rel=1e-6)
    if objective is CONSTRAINT_ONLY:  # scale-free: 1000x every gamma gives 1000x the changed one
        scaled = _apply(1000 * gamma, base.with_mode([0], ABOVE, 10.0), objective, present)
        assert scaled[0] / selfish[0] == pytest.approx(1000.0, rel=1e-6)


def test_swap_exchanges_and_can_combine_with_a_mode():
    gamma = np.array([1.0, 3.0, 0.5, 2.0])
    change = GammaChange.identity(4).with_swap(0, 2)
    np.testing.assert_array_equal(_apply(gamma, change, PAPER), [0.5, 3.0, 1.0, 2.0])
    assert change.altered.tolist() == [True, False, True, False]
    both = _apply(gamma, change.with_mode([1], ABOVE, 10.0), PAPER)
    assert both[1] == pytest.approx(10 * (2.0 + 0.1) - 0.1) and both[0] == 0.5


def test_gamma_values_relative_and_absolute():
    assert str(parse_gamma("x10")) == "x10" and parse_gamma("x10").kind == "times"
    assert parse_gamma("/4").kind == "divide" and parse_gamma("/4").value == 4.0
    assert parse_gamma(" 2.5 ").kind == "absolute"
    assert mode_setting("selfish", None, PAPER) == (ABOVE, 10.0)
    assert mode_setting("yielding", parse_gamma("/3"), PAPER) == (BELOW, 3.0)
    for bad, words in (("x", "expected a number"), ("x1", "factor must be in"), ("/0", "factor must be in"),
                       ("x-2", "factor must be in"), ("inf", "must be finite"), ("1e", "expected a number")):
        with pytest.raises(ValueError, match=words):
            parse_gamma(bad)
    with pytest.raises(ValueError, match="use /F"):
        mode_setting("yielding", parse_gamma("x2"), PAPER)
    with pytest.raises(ValueError, match="drives against the desired control"):
        mode_setting("yielding", parse_gamma("-0.05"), PAPER)
    with pytest.raises(ValueError, match="unknown mode"):
        mode_setting("greedy", None, PAPER)


def test_route_projection_and_arrival_times():
    route = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])  # east, then north
    arc, dist, tangent = project_on_route(np.array([[5.0, 1.0], [11.0, 4.0], [10.0, 0.0]]), route)
    np.testing.assert_allclose(arc, [5.0, 14.0, 10.0])
    np.testing.assert_allclose(dist, [1.0, 1.0, 0.0])
    np.testing.assert_allclose(tangent[1], [0.0, 1.0])
    progress = np.array([0.0, 1.0, 2.0, 4.0])
    assert arrival_time(progress, 3.0, 0.1) == pytest.approx(0.25)
    assert arrival_time(progress, 0.0, 0.1) == 0.0 and arrival_time(progress, 5.0, 0.1) is None
    assert delay(1.0, 1.5, 3.0) == (0.5, False)
    assert delay(1.0, np.nan, 3.0) == (2.0, True)  # not there by the end: at least 2 s later
    assert delay(np.nan, 1.0, 3.0) == (None, False)
