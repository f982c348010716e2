"""The intersection on the ``conflict_point`` kind: agents negotiate the order at the crossing point, and gamma
decides it (default suite: a two-agent crossing), plus the closed-loop check of docs/filter.md (slow)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resp_env.rollout import episode
from resp_env.types import Scene
from scenarios import make_scenario
from scenarios.closed_loop import intersection_closed_loop, with_cbf_kind
from scenarios.crossing_encounters import EncounterConfig, crossing_encounters, encounter_params, passing_order
from scenarios.intersection import route_table


def _crossing_scene(config):
    """Agent 0 from the west and agent 1 from the south, both going straight at 4 m/s and both 22 m before the
    crossing of their lanes at (lane_offset, -lane_offset): the same arrival time, so only gamma tells them apart."""
    route = jnp.asarray(route_table(config)[jnp.array([0, 1]), 0])
    inward = (route[:, 1] - route[:, 0]) / jnp.linalg.norm(route[:, 1] - route[:, 0], axis=-1, keepdims=True)
    to_box = jnp.array([20.0, 24.0]) - config.box_half  # centre distances 20 and 24 m: 22 m to the crossing each
    position = route[:, 1] - inward * to_box[:, None]
    route = route.at[:, 0].set(position)
    speed = jnp.full(2, 4.0)
    return Scene(states=jnp.concatenate([position, inward * speed[:, None]], -1), present=jnp.ones(2, bool),
                 radii=jnp.full(2, config.radius), route=route, desired_speed=speed, u_des=jnp.zeros((2, 2)),
                 agent_id=jnp.arange(2, dtype=jnp.int32))


def test_swapping_gammas_swaps_who_passes_first():
    scenario = make_scenario("intersection", max_agents=2, n_initial=2, arrival_process="none")
    config = scenario.config
    n_steps = 90
    params = with_cbf_kind(scenario, "conflict_point", horizon=n_steps)
    scene = _crossing_scene(config)

    @jax.jit
    def crossing_steps(gammas):
        def one(gamma):
            _, traj = episode(jax.random.PRNGKey(0), params, scene, lambda k, o, s, p: gamma, n_steps)
            position = traj.states[:-1, :, :2]
            # past the crossing: agent 0 (heading +x) beyond x = o, agent 1 (heading +y) beyond y = -o
            past = jnp.stack([position[:, 0, 0] > config.lane_offset, position[:, 1, 1] > -config.lane_offset], -1)
            return jnp.argmax(past, axis=0), jnp.any(past, axis=0), jnp.min(traj.min_distance), jnp.any(traj.collided)

        return jax.vmap(one)(gammas)

    steps, passed, clearance, collided = crossing_steps(jnp.array([[10.0, 0.5], [0.5, 10.0]]))
    steps, passed = np.asarray(steps), np.asarray(passed)
    assert passed.all() and not np.asarray(collided).any() and float(np.min(clearance)) > 0.0
    # The higher gamma (less responsible) passes first, and swapping the gammas swaps the order.
    assert steps[0, 0] < steps[0, 1], steps
    assert steps[1, 1] < steps[1, 0], steps


@pytest.fixture(scope="module")
def encounter_order():
    """Issue 34's protocol (scenarios.crossing_encounters) on ``conflict_point``, three draws of 256 encounters
    (512 worlds each, one compiled rollout): gamma ratios 10-100 with arrival gaps under 1 s, equal gammas, and a
    ratio of exactly 10 with gaps of 1.5-3 s."""
    params = encounter_params("conflict_point")
    draws = {"ratio_10_100": EncounterConfig(seed=0), "equal": EncounterConfig(ratio_range=(1.0, 1.0), seed=1),
             "ratio_10_far": EncounterConfig(ratio_range=(10.0, 10.0), min_gap_s=1.5, max_gap_s=3.0, seed=2)}
    with jax.enable_x64(False):
        return {name: passing_order(params, crossing_encounters(cfg)) for name, cfg in draws.items()}


def test_gamma_decides_who_passes_first_against_arrival_gaps_under_one_second(encounter_order):
    result = encounter_order["ratio_10_100"]
    assert result["higher_gamma_first"] >= 0.9, result
    assert result["swap_flips"] >= 0.8, result
    for gap_bin, cell in result["swap_flips_by_gap_s"].items():
        assert cell["swap_flips"] >= 0.6, (gap_bin, cell)
    assert result["collisions"] == 0 and result["never_passed"] == 0, result
    assert result["longest_stop_s"] <= 10.0, result


def test_equal_gammas_and_long_gaps_let_the_earlier_arrival_pass(encounter_order):
    """Gamma trades against time, it does not dictate: equal gammas, and a ratio of 10 against 1.5-3 s."""
    for name in ("equal", "ratio_10_far"):
        result = encounter_order[name]
        assert result["earlier_arrival_first"] >= 0.95, (name, result)
        assert result["collisions"] == 0 and result["longest_stop_s"] <= 10.0, (name, result)


# 256 episodes in CI's slow run (the 1,000-episode figures of docs/filter.md come from the same function,
# ``scenarios.closed_loop.intersection_closed_loop("conflict_point", 1000, 500)``, about 15 minutes on 2 cores).
EPISODES, STEPS = 256, 500
# The target, zero. Measured over 1,000 episodes (docs/filter.md, "Closed loop"), seeds 7 and 11, the
# paper's objective and constraint_only: 0 collisions, 0 deadlocked and 0 gridlocked agents of ~10,000 each; these
# 256 episodes: 0 / 0 / 0 and 0 fallback steps. (Before issue 34's order key, queue rule, stopping barrier and lost
# paths: 19 deadlocked and 10 gridlocked of ~10,000, and these 256 episodes 9 and 4.)
DEADLOCK_CEILING, GRIDLOCK_CEILING = 0, 0
# Fallback steps (a solve still unconverged after the re-solve, replaced by the safe fallback and reported): 0 of
# the 128,000 steps where the ceilings above were measured, 2 on an AMD EPYC machine of the same kind (same code,
# seeds and jax; XLA:CPU compiles for the host's instruction set, so float32 rounding differs): a ceiling, not zero,
# so that one machine's rounding does not fail CI while a regression still shows.
FALLBACK_CEILING = 4


@pytest.mark.slow
def test_intersection_episodes_no_collision_no_deadlock():
    """256 episodes (one batched rollout) of the intersection on ``conflict_point`` with arrivals (10 agents per
    episode), gammas per agent at the extremes 0.1 / 1e4 and log-uniform between (``scenarios.closed_loop``): no
    collision, no agent that entered at least 35 s before the end still inside, none standing still for the last
    10 s; fallback steps within their ceiling."""
    with jax.enable_x64(False):
        summary = intersection_closed_loop("conflict_point", EPISODES, STEPS)
    assert summary["colliding_episodes"] == 0, summary
    assert summary["deadlocked_agents"] <= DEADLOCK_CEILING, summary
    assert summary["gridlocked_agents"] <= GRIDLOCK_CEILING, summary
    assert summary["fallback_steps"] <= FALLBACK_CEILING, summary
