"""Scenario generators: registry, corridor (backward compatible, k agents from both ends), intersection routes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resp_env.desired import FREE_FLOW_MAX_YAW_RATE, DesiredContext, free_flow
from resp_env.dynamics import step as integrate
from resp_env.env_routes import advance_waypoints, pursuit_yaw_rate, target_heading
from resp_env.filter import FilterParams, unconstrained_optimum
from scenarios import SCENARIOS, CorridorConfig, corridor_scene, make_scenario
from scenarios.base import Scenario
from scenarios.intersection import ROUTES, IntersectionConfig, intersection_scene, route_table


def test_registry():
    assert set(SCENARIOS) == {"corridor", "intersection", "merge"}
    scenario = make_scenario("corridor", n_agents=4)
    assert scenario.name == "corridor" and scenario.max_agents == 4
    scene = scenario(jax.random.PRNGKey(0))
    assert scene.states.shape == (4, 4)
    with pytest.raises(ValueError, match="unknown scenario"):
        make_scenario("roundabout")
    with pytest.raises(TypeError):
        make_scenario("corridor", wheels=3)


def test_every_registered_scenario_keeps_the_scenario_contract():
    for name, (cls, _config) in SCENARIOS.items():
        scenario = make_scenario(name)
        assert issubclass(cls, Scenario) and isinstance(scenario, Scenario), name
        params = scenario.default_params(horizon=7)
        assert params.max_agents == scenario.max_agents and params.arrivals == scenario.arrivals
        assert params.horizon == 7 and len(scenario.extent) == 4
    assert make_scenario("corridor").arrivals is None and make_scenario("intersection").arrivals is not None


def test_a_scenario_missing_part_of_the_contract_cannot_be_built():
    class NoParams(Scenario):  # no default_params, extent, max_agents or __call__
        name: str = "incomplete"

    with pytest.raises(TypeError, match="abstract"):
        NoParams()


def test_the_host_faces_refuse_what_is_not_a_scenario():
    from wrappers.gymnasium_env import RespGymEnv
    from wrappers.pettingzoo_env import RespParallelEnv
    from wrappers.vector import EgoVectorEnv, RespVectorEnv

    not_a_scenario = make_scenario("corridor")(jax.random.PRNGKey(0))  # a Scene: the core takes it, a face cannot
    for face in (RespParallelEnv, RespGymEnv, RespVectorEnv, EgoVectorEnv):
        with pytest.raises(TypeError, match="needs a scenarios.Scenario"):
            face(not_a_scenario)


def test_two_agent_corridor_matches_the_original_sampler():
    config = CorridorConfig()
    key = jax.random.PRNGKey(7)
    scene = corridor_scene(key, config)
    # Independent re-derivation of the original two-agent draw (synthetic data depends on it).
    k_x, k_y, k_v, k_a = jax.random.split(key, 4)
    start = jax.random.uniform(k_x, (2,), minval=2.0, maxval=8.0)
    py = jax.random.uniform(k_y, (2,), minval=-0.3, maxval=0.3)
    speed = jax.random.uniform(k_v, (2,), minval=0.5, maxval=2.0)
    accel = jax.random.uniform(k_a, (2,), minval=0.0, maxval=1.0)
    np.testing.assert_allclose(scene.states[:, 0], [-start[0], start[1]])
    np.testing.assert_allclose(scene.states[:, 1], py)
    np.testing.assert_allclose(scene.states[:, 2], [speed[0], -speed[1]])
    np.testing.assert_allclose(scene.u_des[:, 0], [accel[0], -accel[1]])
    np.testing.assert_allclose(scene.route[:, 1], [[12.0, py[0]], [-12.0, py[1]]])


@pytest.mark.parametrize("n_left", [None, 1, 4])
def test_k_agent_corridor_queues_from_both_ends(n_left):
    config = CorridorConfig(n_agents=5, n_left=n_left)
    for seed in range(5):
        scene = corridor_scene(jax.random.PRNGKey(seed), config)
        x, vx = np.asarray(scene.states[:, 0]), np.asarray(scene.states[:, 2])
        left = x < 0
        expected_left = np.arange(5) % 2 == 0 if n_left is None else np.arange(5) < n_left
        np.testing.assert_array_equal(left, expected_left)
        assert np.all(vx[left] > 0) and np.all(vx[~left] < 0)
        for side in (left, ~left):
            xs = np.sort(x[side])
            assert np.all(np.diff(xs) >= config.spacing - 1e-5)  # queued agents never start overlapping
        np.testing.assert_array_equal(scene.agent_id, np.arange(5))
    with pytest.raises(ValueError, match="n_left"):
        CorridorConfig(n_agents=2, n_left=3)


def test_intersection_routes_are_right_hand_and_end_at_exits():
    config = IntersectionConfig()
    table = route_table(config)
    assert table.shape == (4, 3, config.n_arc + 2, 2)
    length, offset = config.arm_length, config.lane_offset
    entry_dirs = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], float)
    for arm in range(4):
        d = entry_dirs[arm]
        right_of_d = np.array([d[1], -d[0]])
        for r, name in enumerate(ROUTES):
            route = table[arm, r]
            np.testing.assert_allclose(route[0], -length * d + offset * right_of_d, atol=1e-4)
            exit_dir = {"straight": d, "left": np.array([-d[1], d[0]]), "right": right_of_d}[name]
            exit_right = np.array([exit_dir[1], -exit_dir[0]])
            np.testing.assert_allclose(route[-1], length * exit_dir + offset * exit_right, atol=1e-4)
            seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
            assert seg.max() < 2 * length  # a connected polyline, no jumps


def test_route_following_reaches_the_exit_along_a_turn():
    table = jnp.asarray(route_table(IntersectionConfig()))
    route = table[0, 1][None]  # west arm, left turn
    index = jnp.ones(1, jnp.int32)
    exited = False
    for point in np.linspace(0, 1, 200):
        # Walk along the polyline: the target index must advance monotonically and the exit be flagged at the end.
        seg = point * (route.shape[1] - 1)
        k = int(min(seg, route.shape[1] - 2))
        pos = route[0, k] + (seg - k) * (route[0, k + 1] - route[0, k])
        new_index, exited = advance_waypoints(pos[None], route, index, 2.0)
        assert int(new_index[0]) >= int(index[0])
        index = new_index
    assert bool(exited[0]) and int(index[0]) == route.shape[1] - 1


def test_pursuit_yaw_rate_turns_towards_the_waypoint_and_keeps_a_weak_gain_agent_on_a_turn():
    # Closed form: 2 (v x d) / |d|^2, clipped; 0 straight ahead and at rest; |d| floored at 2 m.
    states = jnp.asarray([[0, 0, 4, 0], [0, 0, 4, 0], [0, 0, 0, 0], [0, 0, 10, 0]], jnp.float32)
    route = jnp.asarray([[[10, 0]], [[4, 4]], [[4, 4]], [[0.5, 0.5]]], jnp.float32)
    rate = np.asarray(pursuit_yaw_rate(states, route, jnp.zeros(4, jnp.int32), 1.2))
    np.testing.assert_allclose(rate, [0.0, 2 * 4 * 4 / 32, 0.0, 1.2], atol=1e-6)  # the last: 2 * 5 / 2^2, clipped

    # free_flow at a weak gain (0.19 1/s, MA's fit) through the left turn at 5 m/s: the turn term holds it on the
    # route; without it the agent turns only through its gain and runs wide.
    table = jnp.asarray(route_table(IntersectionConfig()))
    left = table[0, 1][None]

    # And a responsible agent (gamma 0.01, no binding row: the filter's unconstrained optimum) on the same turn:
    # the paper's objective keeps 9% of the turn and runs wide; along_track keeps the turn, in its lane (2 m).
    low_gamma = jnp.full(1, 0.01)
    paper, along = FilterParams(), FilterParams(objective="along_track")

    @jax.jit
    def drive(turn_on, gamma_objective=0):  # 0: u_des itself; 1: paper at low_gamma; 2: along_track at low_gamma
        def body(carry, _):
            x, index = carry
            index, _ = advance_waypoints(x[:, :2], left, index, 2.0)
            turn = turn_on * pursuit_yaw_rate(x, left, index, FREE_FLOW_MAX_YAW_RATE)
            ctx = DesiredContext(desired_speed=jnp.full(1, 5.0), heading=target_heading(x[:, :2], left, index),
                                 recent_accel=jnp.zeros((1, 2)), yaw_rate=turn)
            u_des = free_flow(x, ctx, 0.19)
            u = jnp.select([gamma_objective == 1, gamma_objective == 2],
                           [unconstrained_optimum(u_des, x, low_gamma, paper),
                            unconstrained_optimum(u_des, x, low_gamma, along)], u_des)
            x = integrate(x, u, 0.1)
            return (x, index), x[0, :2]

        start = jnp.concatenate([left[:, 0], 5.0 * (left[:, 1] - left[:, 0]) / jnp.linalg.norm(left[:, 1] - left[:, 0])], -1)
        return jax.lax.scan(body, (start, jnp.ones(1, jnp.int32)), None, length=120)[1]

    def off_route(path):  # largest distance to the route polyline, NumPy
        a, b = np.asarray(left[0, :-1], np.float64), np.asarray(left[0, 1:], np.float64)
        p = np.asarray(path, np.float64)[:, None]
        t = np.clip(np.sum((p - a) * (b - a), -1) / np.maximum(np.sum((b - a) ** 2, -1), 1e-9), 0, 1)
        return float(np.min(np.linalg.norm(p - (a + t[..., None] * (b - a)), axis=-1), axis=1).max())

    assert off_route(drive(1.0)) < 1.0 < 3.0 < off_route(drive(0.0))
    # Measured: u_des 0.8 m, along_track 1.3 m (its speed is not cut for the turn), paper 23.8 m.
    assert off_route(drive(1.0, 2)) < 2.0 < 10.0 < off_route(drive(1.0, 1))


def test_intersection_initial_scene_and_config_errors():
    scene = intersection_scene(jax.random.PRNGKey(0), IntersectionConfig(max_agents=6, n_initial=5))
    assert scene.states.shape == (6, 4)
    np.testing.assert_array_equal(scene.present, [True] * 5 + [False])
    np.testing.assert_array_equal(scene.agent_id, [0, 1, 2, 3, 4, -1])
    speed = np.linalg.norm(np.asarray(scene.states[:5, 2:]), axis=1)
    assert np.all((speed >= 3.0) & (speed <= 5.0))
    # Slot 4 queues behind slot 0 on the west arm, at least the spawn clearance further out.
    assert float(scene.states[0, 0] - scene.states[4, 0]) >= IntersectionConfig().spawn_clearance - 1e-4
    with pytest.raises(ValueError, match="arrival_process"):
        IntersectionConfig(arrival_process="burst")
    with pytest.raises(ValueError, match="n_initial"):
        IntersectionConfig(max_agents=2, n_initial=3)


@pytest.mark.parametrize("n_agents", [24, 50])
def test_large_scenes_start_without_overlap_at_the_queue_density(n_agents):
    """24- and 50-agent scenes (the scale sweep of bench/env.py): every agent present, no two discs overlapping,
    queues at the configured spacing (density does not grow with N: the scene gets longer instead)."""
    import numpy as np

    from resp_env.env import pairwise_clearance

    for scenario in (make_scenario("corridor", n_agents=n_agents),
                     make_scenario("intersection", max_agents=n_agents, n_initial=n_agents)):
        for seed in range(3):
            scene = scenario(jax.random.PRNGKey(seed))
            assert scene.states.shape == (n_agents, 4) and bool(scene.present.all())
            gap, _ = pairwise_clearance(scene.states, scene.radii, scene.present)
            assert float(gap) > 0.0, (scenario.name, seed, float(gap))
            positions = np.asarray(scene.states[:, :2])
            nearest = np.sort(np.linalg.norm(positions[:, None] - positions[None], axis=-1), axis=1)[:, 1]
            assert np.median(nearest) < 12.0  # neighbours stay as close as in the small scenes


def test_off_route_shares_count_each_agent_of_each_episode_once_at_its_worst_distance():
    """``scenarios.closed_loop.off_route_shares`` (the lane-keeping bench's measure): one value per (episode,
    agent id), its largest distance from its route while acting; steps where it does not act are ignored."""
    import types

    from scenarios.closed_loop import off_route_shares

    steps, envs, slots, waypoints = 2, 2, 2, 3
    route = np.zeros((steps + 1, envs, slots, waypoints, 2), np.float32)
    route[..., 0] = np.arange(waypoints) * 10.0  # every route runs along +x
    states = np.zeros((steps + 1, envs, slots, 4), np.float32)
    states[0, 0, 0, 1], states[1, 0, 0, 1] = 3.0, 1.0  # episode 0, agent 7: worst 3 m
    states[0, 1, 1, 1] = 6.0  # episode 1, agent 7 (the same id in another episode): 6 m
    states[1, 1, 0, 1] = 9.0  # episode 1, agent 9 at a step where it does not act: ignored
    acted = np.ones((steps, envs, slots), bool)
    acted[1, 1, 0] = False
    ids = np.broadcast_to(np.array([[7, 8], [9, 7]]), (steps + 1, envs, slots))
    traj = types.SimpleNamespace(states=jnp.asarray(states), route=jnp.asarray(route), acted=acted, agent_id=ids)
    assert off_route_shares(traj) == {"off_route_2m_share": 0.5, "off_route_5m_share": 0.25}
