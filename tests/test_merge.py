"""The merge scenario (``scenarios.merge``, the third scenario on the ``Scenario`` base): its geometry, start
scenes and arrivals (eager, no env compiled), the PettingZoo module ``merge_v0`` through PettingZoo's API test
with the filter on (4 slots), gamma deciding who merges first, and, in the slow run, closed-loop safety over 256
episodes."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resp_env.env import reset
from scenarios import make_scenario
from scenarios.base import Scenario
from scenarios.merge import N_ENTRIES, MergeConfig, route_table


def test_routes_meet_at_the_merge_point_and_share_the_road_after_it():
    config = MergeConfig()
    table = route_table(config)  # (2, 3, 2): main, ramp; entry, merge point, exit
    assert table.shape == (N_ENTRIES, 3, 2)
    np.testing.assert_array_equal(table[:, 1], 0.0)  # both reach the merge point
    np.testing.assert_array_equal(table[0, 2], table[1, 2])  # and leave by the same exit
    main, ramp = table[0, 0], table[1, 0]
    assert main[1] == 0.0 and ramp[1] < 0.0  # the ramp joins from the right of +x traffic
    np.testing.assert_allclose(np.linalg.norm(table[:, 0], axis=-1), config.arm_length, rtol=1e-6)
    heading = np.degrees(np.arctan2(-ramp[1], -ramp[0]))
    np.testing.assert_allclose(heading, config.ramp_angle, rtol=1e-5)


def test_start_scene_alternates_entries_heads_in_and_queues_apart():
    scenario = make_scenario("merge", max_agents=6, n_initial=4)
    assert isinstance(scenario, Scenario) and scenario.name == "merge"
    scene = scenario(jax.random.PRNGKey(3))
    present = np.asarray(scene.present)
    assert present.tolist() == [True] * 4 + [False] * 2
    states, route = np.asarray(scene.states)[:4], np.asarray(scene.route)[:4]
    # Slots 0 and 2 on the main road (y = 0), 1 and 3 on the ramp (below it), each moving towards the merge point.
    assert np.all(states[[0, 2], 1] == 0.0) and np.all(states[[1, 3], 1] < 0.0)
    to_merge = -states[:, :2] / np.linalg.norm(states[:, :2], axis=-1, keepdims=True)
    speed = np.linalg.norm(states[:, 2:], axis=-1)
    np.testing.assert_allclose(np.sum(to_merge * states[:, 2:], axis=-1), speed, rtol=1e-5)
    lo, hi = MergeConfig().speed
    assert np.all((speed >= lo) & (speed <= hi))
    np.testing.assert_allclose(route[:, 0], states[:, :2])  # the route starts where the agent does
    gap = np.linalg.norm(states[2, :2] - states[0, :2]), np.linalg.norm(states[3, :2] - states[1, :2])
    np.testing.assert_allclose(gap, MergeConfig().spawn_clearance, rtol=1e-5)


def test_arrivals_follow_the_process_and_wait_for_a_clear_entry():
    scenario = make_scenario("merge", max_agents=4, n_initial=0, arrival_process="periodic", arrival_period=2.0)
    params = scenario.default_params()
    state, _ = reset(jax.random.PRNGKey(0), params, scenario)
    arrivals = scenario.arrivals
    at = lambda t, s=state: arrivals(jax.random.PRNGKey(t), dataclasses.replace(s, time=jnp.asarray(t, jnp.int32)),  # noqa: E731
                                     params)
    assert np.asarray(at(0).present).tolist() == [True, False]  # entries phase-shifted by half the period
    assert np.asarray(at(10).present).tolist() == [False, True]
    assert not np.asarray(at(5).present).any()
    np.testing.assert_allclose(np.linalg.norm(np.asarray(at(0).states)[:, :2], axis=-1), MergeConfig().arm_length,
                               rtol=1e-6)
    # An agent sitting just inside the main road's entry blocks that entry only.
    blocked = dataclasses.replace(state, present=state.present.at[0].set(True),
                                  states=state.states.at[0, :2].set(jnp.asarray([-MergeConfig().arm_length + 3, 0.0])))
    assert np.asarray(at(0, blocked).present).tolist() == [False, False]
    assert np.asarray(at(10, blocked).present).tolist() == [False, True]
    assert make_scenario("merge", arrival_process="none").arrivals is None


def test_bad_configurations_are_refused():
    with pytest.raises(ValueError, match="arrival_process"):
        MergeConfig(arrival_process="sometimes")
    with pytest.raises(ValueError, match="ramp_angle"):
        MergeConfig(ramp_angle=90.0)
    with pytest.raises(ValueError, match="n_initial"):
        MergeConfig(max_agents=2, n_initial=3)
    with pytest.raises(ValueError, match="on its road"):
        MergeConfig(max_agents=8, n_initial=8, initial_distance=(8.0, 20.0))  # the fourth in a queue starts 50 m out


# Slow marker (issue 33, session 12): the API test with the filter on and an episode stepped from Python (about 20 s
# cold); check_env[resp/Merge-v0] (filter off) stays in the default suite. Assertions unchanged.
@pytest.mark.slow
def test_merge_v0_passes_the_pettingzoo_api_with_the_filter_and_keeps_agents_apart():
    from pettingzoo.test import parallel_api_test

    from wrappers.envs import merge_v0

    env = merge_v0.parallel_env(max_agents=4, max_cycles=60)
    assert env.metadata["name"] == "merge_v0" and env.params.use_filter
    parallel_api_test(env, num_cycles=60)
    env.reset(seed=1)
    closest = np.inf
    while env.agents:
        _, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        assert not any(info["collision"] for info in infos.values())
        closest = min([closest] + [info["min_distance"] for info in infos.values() if info["active"]])
    assert closest > 0.0


def test_gamma_decides_who_merges_first():
    from scenarios.crossing_encounters import EncounterConfig, encounter_params, merge_encounters, passing_order

    # Issue 34's protocol on merges (arrival gaps under 1 s, gamma ratios 10-100, each run as drawn and swapped) on
    # the merge's default (conflict_point) filter. Measured on 256 encounters (bench/crossing_order.py --scenario
    # merge): the higher gamma first in 100% of worlds, the swap flips 100%; the distance kind 53% and 5.5%.
    params = encounter_params("conflict_point", 300, merge=True)
    assert params.filter.cbf.kind == make_scenario("merge").default_params().filter.cbf.kind
    result = passing_order(params, merge_encounters(EncounterConfig(n=24, seed=3)), 300)
    assert result["higher_gamma_first"] >= 0.9 and result["swap_flips"] >= 0.8, result
    assert result["collisions"] == 0 and result["never_passed"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["distance", "conflict_point"])
def test_merge_episodes_no_collision_no_deadlock(kind):
    from scenarios.closed_loop import intersection_closed_loop

    # Measured (seeds 7 and 11, 256 x 50 s): 0 colliding episodes for both kinds; conflict_point (the default)
    # min clearance 0.14 m with 3-7 fallback steps, distance 0.197 m and none (docs/results.md, "The merge").
    result = intersection_closed_loop(kind, 256, 500, scenario="merge")
    assert result["colliding_episodes"] == 0 and result["min_clearance_m"] > 0.0
    assert result["deadlocked_agents"] == 0 and result["gridlocked_agents"] == 0
    assert result["agents_through_per_minute"] > 10.0
