"""The functional simulator core: shapes, determinism, done flags, arrivals, gamma sampler, safety, export."""

import csv

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resp_env.env import pad_scene, reset, step
from resp_env.env_export import export_gif
from resp_env.gamma_sampler import GammaSampler
from resp_env.observation import OBS_NEIGHBOUR, OBS_OWN, observation_size
from resp_env.rollout import episode, replay_worlds, rollout_in_chunks, rollout_jit
from scenarios import make_scenario
from training.data.export import TRACK_COLUMNS, export_trajectory

# Shared with tests/test_pettingzoo_env.py: equal params hash equal, so compiled functions are reused.
CORRIDOR = make_scenario("corridor", n_agents=3)
CORRIDOR_PARAMS = CORRIDOR.default_params(horizon=120)
INTERSECTION = make_scenario("intersection", max_agents=6, arrival_rate=0.5)
INTERSECTION_PARAMS = INTERSECTION.default_params(horizon=120)
N_ENVS, N_STEPS = 16, 120


# The module's rollouts run N_ENVS at a time (rollout_in_chunks): the slow 1,000-episode checks reuse these programs.
@pytest.fixture(scope="module")
def corridor_rollout():
    return rollout_in_chunks(jax.random.PRNGKey(0), CORRIDOR_PARAMS, CORRIDOR, None, N_ENVS, N_STEPS, N_ENVS)


@pytest.fixture(scope="module")
def intersection_rollout():
    return rollout_in_chunks(jax.random.PRNGKey(0), INTERSECTION_PARAMS, INTERSECTION, None, N_ENVS, N_STEPS, N_ENVS)


def test_rollout_in_chunks_keeps_each_episode_and_pads_its_last_chunk(corridor_rollout):
    """Environment b keeps the key ``split(key, n_envs)[b]`` whatever the number of environments and the chunk:
    21 environments in chunks of 16 (the last padded) start with the 16 of one chunk."""
    _, sixteen = corridor_rollout
    final, more = rollout_in_chunks(jax.random.PRNGKey(0), CORRIDOR_PARAMS, CORRIDOR, None, N_ENVS + 5, N_STEPS, N_ENVS)
    assert final.states.shape[0] == N_ENVS + 5 and more.states.shape[:2] == (N_STEPS + 1, N_ENVS + 5)
    for a, b in zip(jax.tree_util.tree_leaves(sixteen), jax.tree_util.tree_leaves(more)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[:, :N_ENVS])
    assert not np.array_equal(np.asarray(more.states[:, N_ENVS:]), np.asarray(more.states[:, :5]))  # not copies
    with pytest.raises(ValueError, match="chunk"):
        rollout_in_chunks(jax.random.PRNGKey(0), CORRIDOR_PARAMS, CORRIDOR, None, 4, 5, 0)


class _GammaPolicy(eqx.Module):
    """Memoryless responsibility policy with a traced gamma (so every world of a batch may hold its own)."""

    gamma: jax.Array

    def __call__(self, key, obs, state, params):
        return jnp.full(state.present.shape, self.gamma, state.states.dtype)


@pytest.mark.slow  # two programs of their own (~10 s cold); the counterfactual tests run replay_worlds by default
def test_replay_worlds_runs_each_world_as_its_own_episode():
    # Two worlds, each its own scene and gamma, on one key: each equals that scene's episode with that policy.
    scenes = [CORRIDOR(jax.random.PRNGKey(s)) for s in (3, 4)]
    gammas = np.asarray([0.05, 20.0], np.float32)
    stacked = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *scenes)  # host: no programs
    key, n_steps = jax.random.PRNGKey(7), 30
    worlds = eqx.filter_jit(replay_worlds)(key, CORRIDOR_PARAMS, stacked, _GammaPolicy, gammas, n_steps)
    one = eqx.filter_jit(episode)
    for b in range(2):
        _, alone = one(key, CORRIDOR_PARAMS, scenes[b], _GammaPolicy(gammas[b]), n_steps)
        np.testing.assert_allclose(np.asarray(worlds.states[:, b]), np.asarray(alone.states), atol=1e-5)
        np.testing.assert_array_equal(np.asarray(worlds.gamma[:, b]), np.asarray(alone.gamma))
    assert worlds.states.shape[:2] == (n_steps + 1, 2) and worlds.u_safe.shape[:2] == (n_steps, 2)


def test_reset_shapes_and_observation_layout():
    state, obs = jax.jit(reset, static_argnums=(1, 2))(jax.random.PRNGKey(1), INTERSECTION_PARAMS, INTERSECTION)
    n = INTERSECTION_PARAMS.max_agents
    assert obs.shape == (n, observation_size(INTERSECTION_PARAMS)) == (n, OBS_OWN + OBS_NEIGHBOUR * 4)
    assert obs.dtype == jnp.float32
    present = np.asarray(state.present)
    assert present.sum() == 4 and not present[4:].any()
    np.testing.assert_array_equal(np.asarray(state.agent_id), [0, 1, 2, 3, -1, -1])
    assert int(state.next_id) == 4
    o = np.asarray(obs)
    np.testing.assert_allclose(o[:4, :4], np.asarray(state.states)[:4], rtol=1e-6)
    assert (o[:4, OBS_OWN - 1] == 1).all() and (o[4:] == 0).all()  # active flag; empty slots observe zeros
    # Neighbours: three others present, nearest first, fourth entry masked out.
    nb = o[0, OBS_OWN:].reshape(4, OBS_NEIGHBOUR)
    np.testing.assert_array_equal(nb[:, -1], [1, 1, 1, 0])
    d = np.linalg.norm(nb[:3, :2], axis=1)
    assert np.all(np.diff(d) >= 0)
    rel = np.asarray(state.states)[1:4, :2] - np.asarray(state.states)[0, :2]
    np.testing.assert_allclose(np.sort(np.linalg.norm(rel, axis=1)), d, rtol=1e-5)


def test_same_seed_same_rollout_and_other_seed_differs(corridor_rollout):
    _, traj = corridor_rollout  # in chunks: the same episodes as one rollout_jit batch
    _, again = rollout_jit(jax.random.PRNGKey(0), CORRIDOR_PARAMS, CORRIDOR, None, N_ENVS, N_STEPS)
    for a, b in zip(jax.tree_util.tree_leaves(traj), jax.tree_util.tree_leaves(again)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    _, other = rollout_jit(jax.random.PRNGKey(1), CORRIDOR_PARAMS, CORRIDOR, None, N_ENVS, N_STEPS)
    assert not np.allclose(np.asarray(traj.states), np.asarray(other.states))


def test_trajectory_shapes_and_recorded_gamma(corridor_rollout):
    _, traj = corridor_rollout
    n = CORRIDOR_PARAMS.max_agents
    assert traj.states.shape == (N_STEPS + 1, N_ENVS, n, 4)
    assert traj.u_safe.shape == traj.u_des.shape == (N_STEPS, N_ENVS, n, 2)
    assert traj.gamma.shape == (N_STEPS, N_ENVS, n) and traj.slack.shape == (N_STEPS, N_ENVS)
    # Bimodal corridor law, drawn once per episode: constant over time, gamma_2 = 1 - gamma_1.
    g = np.asarray(traj.gamma)
    acted = np.asarray(traj.acted)
    first = g[0]
    assert np.all(np.where(acted, g == first[None], True))
    np.testing.assert_allclose(first[:, 0] + first[:, 1], 1.0, atol=1e-6)
    modes = first[:, 0] > 0.5
    assert 0 < modes.sum() < N_ENVS


def test_filter_on_small_batches_have_no_collision(corridor_rollout, intersection_rollout):
    for _, traj in (corridor_rollout, intersection_rollout):
        assert not np.asarray(traj.collided).any()
        assert float(np.asarray(traj.min_distance).min()) >= 0.0


def test_filter_off_corridor_collides():
    params = make_scenario("corridor", n_agents=2).default_params(use_filter=False, horizon=120)
    scenario = make_scenario("corridor", n_agents=2)
    _, traj = rollout_jit(jax.random.PRNGKey(0), params, scenario, None, 64, 120)
    collided_envs = np.asarray(traj.collided).any(axis=(0, 2))
    assert collided_envs.mean() > 0.9
    assert np.all(np.asarray(traj.slack) == 0)
    # Unfiltered: the applied control is the (clipped) desired control.
    np.testing.assert_allclose(np.asarray(traj.u_safe), np.clip(np.asarray(traj.u_des), -5, 5))


def test_termination_and_truncation_are_kept_apart(corridor_rollout):
    _, traj = corridor_rollout
    term, trunc, arrived = (np.asarray(x) for x in (traj.terminated, traj.truncated, traj.arrived))
    assert not (term & trunc).any()
    np.testing.assert_array_equal(term, arrived)  # no collisions, so every termination is an arrival
    assert term.any()
    assert not trunc[:-1].any()  # time limit only at the last step (horizon == N_STEPS)
    present = np.asarray(traj.present)
    np.testing.assert_array_equal(trunc[-1], present[-2] & ~term[-1])
    # A terminated agent leaves at the next step and its slot stays empty (corridor has no arrivals).
    t, b, i = np.nonzero(term)
    assert not present[t + 1, b, i].any()


def test_intersection_arrivals_reuse_slots_with_fresh_ids(intersection_rollout):
    _, traj = intersection_rollout
    ids = np.asarray(traj.agent_id)
    present = np.asarray(traj.present)
    term = np.asarray(traj.terminated)
    np.testing.assert_array_equal(ids >= 0, present)
    reused = 0
    for b in range(N_ENVS):
        seen_slots: dict[int, int] = {}
        ended: set[int] = set()
        for t in range(N_STEPS + 1):
            for slot in np.nonzero(present[t, b])[0]:
                agent = int(ids[t, b, slot])
                assert agent not in ended, "an id came back after its agent left"
                assert seen_slots.setdefault(agent, slot) == slot, "an agent changed slot"
            if t < N_STEPS:
                ended |= {int(ids[t, b, s]) for s in np.nonzero(term[t, b])[0]}
        reused += len(seen_slots) > INTERSECTION_PARAMS.max_agents
        assert sorted(seen_slots) == list(range(len(seen_slots)))  # ids are handed out in order
    assert reused > 0, "no slot was ever reused by a later arrival"


def test_periodic_arrivals_and_spawn_clearance():
    scenario = make_scenario("intersection", max_agents=8, n_initial=0, arrival_process="periodic", arrival_period=2.0)
    params = scenario.default_params(horizon=30, use_filter=False)  # arrivals only: spare the filter's compile
    state, _ = reset(jax.random.PRNGKey(0), params, scenario)
    assert not np.asarray(state.present).any()
    spawned_at = []
    step_jit = jax.jit(step, static_argnums=(3,))
    for t in range(20):
        state, _, _, _, _, info = step_jit(jax.random.PRNGKey(t), state, state.gamma, params)
        spawned_at.append(int(np.asarray(info.spawned).sum()))
    # Period 2 s = 20 steps, arms phase-shifted by 5 steps; arrivals see the time after the move (1, 2, ...).
    np.testing.assert_array_equal(np.nonzero(spawned_at)[0], [4, 9, 14, 19])
    np.testing.assert_array_equal(np.asarray(state.agent_id)[:4], [0, 1, 2, 3])
    # A candidate whose entry point is within the clearance of a present agent is held back.
    arrivals = params.arrivals
    blocked = arrivals(jax.random.PRNGKey(0), state.__class__(**{**state.__dict__, "time": jnp.asarray(20)}), params)
    assert not bool(blocked.present[0])  # arm 0's car entered 1.5 s ago: still within 10 m of the entry


def test_step_jit_vmap_and_control_mode_matches_responsibility_mode():
    # Filter off to keep compile time low: this checks the action plumbing of the two modes (the filter's
    # equivalence follows since it receives identical inputs, checked through u_des and gamma).
    scenario = make_scenario("corridor", n_agents=2)
    resp_params = scenario.default_params(gamma=GammaSampler(kind="uniform"), use_filter=False)
    ctrl_params = scenario.default_params(gamma=GammaSampler(kind="uniform"), action_mode="control", use_filter=False)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    state, _ = jax.vmap(lambda k: reset(k, resp_params, scenario))(keys)
    vstep = jax.jit(jax.vmap(step, in_axes=(0, 0, 0, None)), static_argnums=(3,))
    s1, o1, r1, *_ , i1 = vstep(keys, state, state.gamma, resp_params)
    s2, o2, r2, *_ , i2 = vstep(keys, state, state.u_des, ctrl_params)  # corridor u_des is the constant accel
    np.testing.assert_allclose(np.asarray(i1.u_safe), np.asarray(i2.u_safe), atol=1e-5)
    np.testing.assert_allclose(np.asarray(i1.u_des), np.asarray(i2.u_des), atol=1e-6)
    np.testing.assert_allclose(np.asarray(i1.gamma), np.asarray(i2.gamma), atol=1e-6)
    np.testing.assert_allclose(np.asarray(o1), np.asarray(o2), atol=1e-5)
    assert o1.shape == (4, 2, observation_size(resp_params))


def test_per_step_gamma_changes_every_step():
    scenario = make_scenario("corridor", n_agents=2)
    params = scenario.default_params(gamma=GammaSampler(kind="uniform", resample="step"), use_filter=False)
    _, traj = rollout_jit(jax.random.PRNGKey(0), params, scenario, None, 2, 5)
    g = np.asarray(traj.gamma)
    assert np.all(np.abs(np.diff(g, axis=0)) > 0)
    assert np.all((g >= 0.1) & (g <= 1.0))


def test_bad_input_errors():
    scene = CORRIDOR(jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="max_agents"):
        pad_scene(scene, 2)
    with pytest.raises(ValueError, match="action_mode"):
        CORRIDOR.default_params(action_mode="steer")
    with pytest.raises(ValueError, match="gamma sampler kind"):
        GammaSampler(kind="beta")
    with pytest.raises(ValueError, match="n_envs"):
        rollout_jit(jax.random.PRNGKey(0), CORRIDOR_PARAMS, CORRIDOR, None, 0, 5)


def test_export_tracks_and_gif(corridor_rollout, tmp_path):
    _, traj = corridor_rollout
    small = jax.tree_util.tree_map(lambda x: x[:, :2], traj)
    paths = export_trajectory(small, tmp_path, "sim_corridor", CORRIDOR_PARAMS.dt)
    assert [p.name for p in paths] == ["vehicle_tracks_000.csv", "vehicle_tracks_001.csv"]
    assert paths[0].parent == tmp_path / "recorded_trackfiles" / "sim_corridor"
    with open(paths[0]) as handle:
        rows = list(csv.DictReader(handle))
    assert tuple(rows[0]) == TRACK_COLUMNS
    first = [r for r in rows if r["track_id"] == "1"]
    assert first[0]["frame_id"] == "1" and first[0]["timestamp_ms"] == "100"
    np.testing.assert_allclose(float(first[1]["x"]), float(np.asarray(traj.states[1, 0, 0, 0])), atol=1e-3)
    n_present = int(np.asarray(traj.present[:, 0]).sum())
    assert len(rows) == n_present
    with pytest.raises(ValueError, match="10 Hz"):
        export_trajectory(small, tmp_path, "x", 0.03)
    short = jax.tree_util.tree_map(lambda x: x[:4], small)
    gif = export_gif(short, tmp_path / "clip.gif", extent=CORRIDOR.extent)
    import imageio.v2 as imageio

    frames = imageio.mimread(gif)
    assert len(frames) == short.states.shape[0] == 4 and frames[0].shape[-1] in (3, 4)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["corridor", "intersection"])
def test_filter_on_thousand_episodes_no_collision(name):
    scenario, params = (CORRIDOR, CORRIDOR_PARAMS) if name == "corridor" else (INTERSECTION, INTERSECTION_PARAMS)
    # N_ENVS at a time: the program of the default suite's small batches (compiled once, then from the cache).
    _, traj = rollout_in_chunks(jax.random.PRNGKey(1234), params, scenario, None, 1000, N_STEPS, N_ENVS)
    assert not np.asarray(traj.collided).any()
    assert float(np.asarray(traj.min_distance).min()) >= 0.0


def test_speed_limit_holds_under_full_throttle():
    # Control mode at +u_max for 10 s would reach 50 m/s per component; the declared limit (30 m/s) holds, through
    # the same per-agent box the filter receives (control_bounds), and braking stays allowed above the limit.
    from resp_env.env import control_bounds

    scenario = make_scenario("corridor", n_agents=2)
    params = scenario.default_params(action_mode="control", use_filter=False, horizon=100)
    assert params.speed_limit == 30.0
    state, _ = reset(jax.random.PRNGKey(0), params, scenario)
    throttle = jnp.full((params.max_agents, 2), params.filter.u_max)

    def body(s, k):
        s, *_, info = step(k, s, throttle, params)
        return s, jnp.max(jnp.abs(s.states[:, 2:]))

    _, top = jax.jit(lambda s: jax.lax.scan(body, s, jax.random.split(jax.random.PRNGKey(1), 100)))(state)
    assert float(top.max()) <= params.speed_limit + 1e-4
    assert float(top[-1]) >= params.speed_limit - 1e-4  # it does reach the limit
    fast = jnp.array([[0.0, 0.0, 40.0, -29.9]])
    lower, upper = control_bounds(fast, params)
    np.testing.assert_allclose(np.asarray(upper), [[-5.0, 5.0]])
    np.testing.assert_allclose(np.asarray(lower), [[-5.0, -1.0]], atol=1e-4)
    with pytest.raises(ValueError, match="speed_limit"):
        scenario.default_params(speed_limit=0.0)


def test_unsafe_start_is_reported_by_reset_and_refused_by_check_start():
    from resp_env.env import check_start
    from resp_env.types import Scene

    scenario = make_scenario("corridor", n_agents=2)
    params = scenario.default_params(use_filter=True)
    safe = scenario(jax.random.PRNGKey(0))
    state, _ = reset(jax.random.PRNGKey(0), params, safe)
    assert not np.asarray(state.unsafe_start).any()
    check_start(safe, params)  # no error
    # Head-on at 10 m/s each from 6 m: cannot stop within the clearance at u_max = 5 m/s^2 (needs 20 m).
    states = jnp.array([[-3.0, 0.0, 10.0, 0.0], [3.0, 0.0, -10.0, 0.0]])
    head_on = Scene(states=states, present=jnp.ones(2, bool), radii=jnp.full(2, 0.5), route=safe.route,
                    desired_speed=jnp.ones(2), u_des=jnp.zeros((2, 2)), agent_id=jnp.array([7, 8]))
    state, _ = jax.jit(reset, static_argnums=(1,))(jax.random.PRNGKey(0), params, head_on)
    assert np.asarray(state.unsafe_start).tolist() == [True, True]
    with pytest.raises(ValueError, match=r"unsafe start: agents \[7, 8\]"):
        check_start(head_on, params)
    # Separating at the same speeds is a safe start.
    check_start(Scene(**{**head_on.__dict__, "states": states.at[:, 2].multiply(-1.0)}), params)


def test_scenario_starts_are_admissible_and_arrivals_wait_when_unsafe(intersection_rollout):
    from resp_env.env import start_unsafe

    for name, (scenario, params) in {"corridor": (CORRIDOR, CORRIDOR_PARAMS),
                                     "intersection": (INTERSECTION, INTERSECTION_PARAMS)}.items():
        def unsafe_starts(key, scenario=scenario, params=params):  # one program, not op by op
            scene = pad_scene(scenario(key), params.max_agents)
            return start_unsafe(scene.states, scene.radii, scene.present, params)

        unsafe = jax.jit(jax.vmap(unsafe_starts))(jax.random.split(jax.random.PRNGKey(5), 256))
        assert not np.asarray(unsafe).any(), name
    _, traj = intersection_rollout
    held = np.asarray(traj.arrivals_held)
    assert held.dtype.kind == "i" and (held >= 0).all()
