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


# 256 episodes in CI's slow run (the 1,000-episode figures of docs/filter.md come from the same function,
# ``scenarios.closed_loop.intersection_closed_loop("conflict_point", 1000, 500)``, about 15 minutes on 2 cores).
EPISODES, STEPS = 256, 500
# Ceilings, not zero (so a regression shows; the pattern of tests/test_cbf_kinds.py): the target of no
# deadlock is not met. Measured over 1,000 episodes (docs/filter.md, "Closed loop"): 0 collisions, 19 of the
# ~10,000 agents still inside 35 s after entering, 10 standing still for the last 10 s (gridlocks); these 256
# episodes: 0 collisions, 9 deadlocked and 4 gridlocked of ~2,560 agents, 0 fallback steps. The ceilings leave
# headroom for float differences between machines and solver changes.
DEADLOCK_CEILING, GRIDLOCK_CEILING = 15, 8
# Fallback steps (a solve still unconverged after the re-solve, replaced by the safe fallback and reported): 0 of
# the 128,000 steps where the ceilings above were measured, 2 on an AMD EPYC machine of the same kind (same code,
# seeds and jax; XLA:CPU compiles for the host's instruction set, so float32 rounding differs): a ceiling, not zero,
# so that one machine's rounding does not fail CI while a regression still shows.
FALLBACK_CEILING = 4


@pytest.mark.slow
def test_intersection_episodes_no_collision_deadlocks_under_ceiling():
    """256 episodes (one batched rollout) of the intersection on ``conflict_point`` with arrivals (10 agents per
    episode), gammas per agent at the extremes 0.1 / 1e4 and log-uniform between (``scenarios.closed_loop``): no
    collision; fallback steps, agents that entered at least 35 s before the end still inside and agents standing
    still for the last 10 s within their ceilings."""
    with jax.enable_x64(False):
        summary = intersection_closed_loop("conflict_point", EPISODES, STEPS)
    assert summary["colliding_episodes"] == 0, summary
    assert summary["deadlocked_agents"] <= DEADLOCK_CEILING, summary
    assert summary["gridlocked_agents"] <= GRIDLOCK_CEILING, summary
    assert summary["fallback_steps"] <= FALLBACK_CEILING, summary
