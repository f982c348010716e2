"""The PettingZoo wrapper (``wrappers.pettingzoo_env``): official API/seed/render tests, late arrivals, scene
resets, agreement with the core."""

import warnings

import jax
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test, render_test
from pettingzoo.utils.conversions import parallel_to_aec

from resp_env.observation import OBS_OWN, OWN_FEATURES
from resp_env.spaces import action_of_gamma
from wrappers.pettingzoo_env import RespParallelEnv
from resp_env.rollout import rollout_jit
from scenarios import make_scenario
from wrappers.envs import intersection_v0

# Equal params hash equal, so envs of this module share compiled steps: the intersection's are the versioned
# module's (``intersection_v0`` caps an episode's agents), so the direct envs and the module's envs below share
# one program per roster kind instead of two.
CORRIDOR = make_scenario("corridor", n_agents=3)
CORRIDOR_PARAMS = CORRIDOR.default_params(horizon=120)
INTERSECTION, INTERSECTION_PARAMS = intersection_v0.configure(max_cycles=120, max_agents=6, arrival_rate=0.5)


def corridor_env(render_mode=None, fixed_roster=False):
    return RespParallelEnv(CORRIDOR, CORRIDOR_PARAMS, render_mode=render_mode, fixed_roster=fixed_roster)


def intersection_env(render_mode=None, fixed_roster=False):
    return RespParallelEnv(INTERSECTION, INTERSECTION_PARAMS, render_mode=render_mode, fixed_roster=fixed_roster)


# The intersection with a dynamic roster is the longest (issue 33): it runs in the slow marker.
@pytest.mark.parametrize(("make", "fixed_roster"), [
    pytest.param(corridor_env, False, id="dynamic-corridor"), pytest.param(corridor_env, True, id="fixed-corridor"),
    pytest.param(intersection_env, False, id="dynamic-intersection", marks=pytest.mark.slow),
    pytest.param(intersection_env, True, id="fixed-intersection")])
def test_parallel_api(make, fixed_roster):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(make(fixed_roster=fixed_roster), num_cycles=200)
    messages = {str(w.message) for w in caught}
    # possible_agents is an upper bound on arrivals, so PettingZoo may note that not all of them finished.
    messages.discard("No agents present but not all possible_agents are terminated or truncated")
    assert not any("given" in m for m in messages), messages


# Slow marker (issue 33): pettingzoo's seed check steps two whole episodes from Python (about 20 s cold); the
# default suite keeps the core's seed determinism (tests/test_env.py) and the parallel API checks.
@pytest.mark.slow
def test_parallel_seed():
    parallel_seed_test(intersection_env)


def test_render():
    render_test(lambda render_mode=None: parallel_to_aec(intersection_env(render_mode=render_mode)))
    env = corridor_env(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 10  # discs, arrows and routes were drawn


def test_late_arrivals_get_new_names_in_all_dicts():
    env = intersection_env()
    obs, infos = env.reset(seed=5)
    seen = set(env.agents)
    left = set()
    arrivals = 0
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        before = set(env.agents)
        obs, rewards, terms, truncs, infos = env.step(actions)
        keys = set(obs)
        assert keys == set(rewards) == set(terms) == set(truncs) == set(infos)
        new = keys - before
        for agent in new:
            assert agent not in seen, f"name {agent} reused"
            assert rewards[agent] == 0 and not terms[agent] and not truncs[agent]
            assert env.observation_space(agent).contains(obs[agent])
        assert keys >= before
        arrivals += len(new)
        seen |= new
        finished = {a for a in keys if terms[a] or truncs[a]}
        assert not finished & set(env.agents)
        left |= finished
        assert not set(env.agents) & left
        assert set(env.agents) <= set(env.possible_agents)
    assert arrivals > 0
    ids = sorted(int(a.split("_")[1]) for a in seen)
    assert ids == list(range(len(ids)))


def test_fixed_roster_keeps_all_slots_with_active_flag():
    env = intersection_env(fixed_roster=True)
    obs, infos = env.reset(seed=2)
    assert env.agents == env.possible_agents == [f"slot_{i}" for i in range(INTERSECTION_PARAMS.max_agents)]
    assert [infos[a]["active"] for a in env.agents] == [True] * 4 + [False] * 2
    assert [obs[a][OBS_OWN - 1] for a in env.agents] == [1, 1, 1, 1, 0, 0]
    for _ in range(30):
        obs, rewards, terms, truncs, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        assert set(obs) == set(env.possible_agents)
        for a in env.agents:
            assert obs[a][OBS_OWN - 1] == float(infos[a]["active"]) or infos[a]["arrived"] or infos[a]["collision"]


def test_reset_from_scene_starts_there():
    env = corridor_env()
    scene = CORRIDOR(jax.random.PRNGKey(42))
    obs, infos = env.reset(seed=0, options={"scene": scene})
    np.testing.assert_allclose(np.stack([obs[a][:4] for a in env.agents]), np.asarray(scene.states), rtol=1e-6)
    with pytest.raises(TypeError, match="Scene"):
        env.reset(options={"scene": "corridor"})
    with pytest.raises(KeyError, match="not an active agent"):
        env.step({"agent_99": np.array([0.5], np.float32)})


def test_wrapper_and_batched_core_agree_step_by_step():
    n_envs, n_steps = 16, 120  # the rollout of tests/test_env.py (already compiled there)
    key = jax.random.PRNGKey(0)
    _, traj = rollout_jit(key, CORRIDOR_PARAMS, CORRIDOR, None, n_envs, n_steps)
    env_index = 3
    env = corridor_env()
    obs, _ = env.reset(options={"key": jax.random.split(key, n_envs)[env_index]})
    states, present, ids = (np.asarray(x[:, env_index]) for x in (traj.states, traj.present, traj.agent_id))
    u_safe, rewards = np.asarray(traj.u_safe[:, env_index]), np.asarray(traj.rewards[:, env_index])
    for t in range(n_steps):
        names = {f"agent_{ids[t, s]}": s for s in np.nonzero(present[t])[0]}
        assert set(env.agents) == set(names)
        for a, s in names.items():
            np.testing.assert_allclose(obs[a][:4], states[t, s], atol=1e-4)
        # The rollout's default policy acts with the sampled gamma, which the observation carries; the action is
        # that gamma on the normalised scale (resp_env.spaces), so this also checks the scale's round trip.
        gamma = OWN_FEATURES.index("gamma")
        obs, rew, terms, truncs, infos = env.step(
            {a: np.asarray(action_of_gamma(obs[a][gamma:gamma + 1], CORRIDOR_PARAMS)) for a in env.agents})
        for a, s in names.items():
            np.testing.assert_allclose(infos[a]["u_safe"], u_safe[t, s], atol=1e-4)
            np.testing.assert_allclose(rew[a], rewards[t, s], atol=1e-4)
        if not env.agents:
            break


# ----- the versioned modules and PettingZoo conventions ------------------------------------------------------------
def small(module, **defaults):
    """``module`` with smaller default scenes (PettingZoo's module tests call ``parallel_env(**kw)``/``env(**kw)``)."""
    from types import SimpleNamespace

    return SimpleNamespace(
        parallel_env=lambda **kw: module.parallel_env(**{**defaults, **kw}),
        env=lambda **kw: module.env(**{**defaults, **kw}),
    )


SMALL_CORRIDOR = dict(n_agents=3)
SMALL_INTERSECTION = dict(max_agents=6, arrival_rate=0.5)


def test_versioned_modules_metadata_and_factories():
    from wrappers.envs import corridor_v0, intersection_v0

    for module, name, kw in ((corridor_v0, "corridor_v0", SMALL_CORRIDOR),
                             (intersection_v0, "intersection_v0", SMALL_INTERSECTION)):
        par = module.parallel_env(max_cycles=120, **kw)
        assert isinstance(par, module.raw_env)
        meta = par.metadata
        assert meta["name"] == name and meta["is_parallelizable"] and meta["render_fps"] > 0
        assert set(meta["render_modes"]) == {"rgb_array", "human"}
        aec = module.env(max_cycles=120, **kw)
        assert aec.metadata["name"] == name
        aec.reset(seed=0)
        # state() works through parallel_to_aec and the wrappers, and lies in state_space.
        assert par.state_space.contains(aec.state()) and aec.state_space == par.state_space


@pytest.mark.parametrize("which", ["corridor", "intersection"])
def test_max_cycles_and_aec_api(which):
    from pettingzoo.test import api_test, max_cycles_test

    from wrappers.envs import corridor_v0, intersection_v0

    module, kw = (corridor_v0, SMALL_CORRIDOR) if which == "corridor" else (intersection_v0, SMALL_INTERSECTION)
    max_cycles_test(small(module, **kw))
    api_test(module.env(max_cycles=120, **kw), num_cycles=50)


def test_aec_api_with_arrivals_and_departures():
    from pettingzoo.test import api_test

    from wrappers.envs import intersection_v0

    api_test(intersection_v0.env(fixed_roster=False, max_cycles=120, **SMALL_INTERSECTION), num_cycles=150)


def test_intersection_v0_possible_agents_are_bounded_and_never_reused_within_an_episode():
    from wrappers.envs import intersection_v0

    env = intersection_v0.parallel_env(fixed_roster=False, max_cycles=120, **SMALL_INTERSECTION)
    assert len(env.possible_agents) == 8 * 6  # EPISODE_AGENTS_PER_SLOT * max_agents, not 6 + 4 * horizon
    for seed in (0, 1):
        env.reset(seed=seed)
        seen = set(env.agents)
        while env.agents:
            obs, *_ = env.step({})
            new = set(obs) - seen
            assert not (new & seen)
            seen |= set(obs)
        assert seen <= set(env.possible_agents) and "agent_0" in seen  # names restart every episode


def test_observations_and_state_are_finite_and_in_their_spaces():
    env = intersection_env()
    obs, _ = env.reset(seed=3)
    space = env.observation_space(env.agents[0])
    assert np.isfinite(space.low).all() and np.isfinite(space.high).all()
    for _ in range(40):
        for a, o in obs.items():
            assert env.observation_space(a).contains(o), a
        assert env.state_space.contains(env.state())
        obs, *_ = env.step({})
        if not env.agents:
            break
    # Far outside the declared limits the features saturate at the bounds instead of leaving the space.
    scene = CORRIDOR(jax.random.PRNGKey(0))
    far = scene.__class__(**{**scene.__dict__, "states": scene.states.at[0, 0].set(1e4)})
    obs, _ = corridor_env().reset(seed=0, options={"scene": far})
    assert obs["agent_0"][0] == CORRIDOR_PARAMS.observation_limits.position


def test_unknown_reset_option_is_refused():
    env = corridor_env()
    with pytest.raises(ValueError, match="unknown reset option.*'sceen'"):
        env.reset(seed=0, options={"sceen": None})


def test_human_render_without_a_window_warns():
    import matplotlib

    assert matplotlib.get_backend().lower() == "agg"  # the test session is headless
    env = corridor_env(render_mode="human")
    with pytest.warns(UserWarning, match="cannot open a window"):
        env.reset(seed=0)


def test_fixed_roster_flags_each_occupants_last_step():
    env = corridor_env(fixed_roster=True)
    env.reset(seed=5)
    finished = {}
    while env.agents:
        obs, rewards, terms, truncs, infos = env.step({})
        for a, info in infos.items():
            assert info["agent_terminated"] == (info["arrived"] or info["collision"])
            if info["agent_terminated"] or info["agent_truncated"]:
                assert a not in finished, "an occupant is flagged once"
                finished[a] = info["agent_id"]
    assert set(finished) == set(env.possible_agents)  # every corridor agent's last step was flagged


def test_shared_reward_gives_every_agent_the_team_mean():
    from wrappers.envs import corridor_v0

    env = corridor_v0.parallel_env(max_cycles=120, shared_reward=True, fixed_roster=False, **SMALL_CORRIDOR)
    own = corridor_env()
    env.reset(seed=0)
    own.reset(seed=0)
    for _ in range(20):
        _, team, *_ = env.step({})
        _, rewards, *_ = own.step({})
        np.testing.assert_allclose(list(team.values()), np.mean(list(rewards.values())), rtol=1e-5)


def test_ego_frame_rotates_vectors_and_keeps_distances():
    from wrappers.envs import corridor_v0
    from resp_env.observation import OBS_NEIGHBOUR

    ego = corridor_v0.parallel_env(max_cycles=120, observation_frame="ego", fixed_roster=False, **SMALL_CORRIDOR)
    world = corridor_env()
    obs_e, _ = ego.reset(seed=1)
    obs_w, _ = world.reset(seed=1)
    for a in obs_w:
        e, w = obs_e[a], obs_w[a]
        np.testing.assert_allclose(e[:2], w[:2])  # positions stay world coordinates
        assert e[4] > 0 and abs(e[5]) < 1e-3  # the target waypoint lies straight ahead
        for start in (2, 4, 6, OBS_OWN, OBS_OWN + 2, OBS_OWN + OBS_NEIGHBOUR):
            np.testing.assert_allclose(np.linalg.norm(e[start:start + 2]), np.linalg.norm(w[start:start + 2]),
                                       rtol=1e-5, atol=1e-5)


def test_bounded_box_samples_like_gymnasium_box():
    import gymnasium

    from resp_env.spaces import BoundedBox

    ours, theirs = BoundedBox(-2.0, 3.0, (3,), np.float32), gymnasium.spaces.Box(-2.0, 3.0, (3,), np.float32)
    ours.seed(7)
    theirs.seed(7)
    for _ in range(5):
        np.testing.assert_array_equal(ours.sample(), theirs.sample())


# ----- dynamic episodes run until the horizon while arrivals are due ------------------------------------------------
# Arrivals only (no filter: cheap to compile): one car every 10 s from arm 1, 2, ... (period 40 s, quarter phases),
# each crossing the short arms in ~5 s, so the scene is empty between cars.
GAPS = make_scenario("intersection", max_agents=2, n_initial=0, arm_length=12.0, arrival_process="periodic",
                     arrival_period=40.0, spawn_clearance=5.0)
GAPS_PARAMS = GAPS.default_params(horizon=250, use_filter=False)


def test_dynamic_episode_skips_empty_stretches_and_replays_the_rollout():
    key = jax.random.PRNGKey(3)
    _, traj = rollout_jit(key, GAPS_PARAMS, GAPS, None, 1, GAPS_PARAMS.horizon)
    present, ids, states = (np.asarray(x[:, 0]) for x in (traj.present, traj.agent_id, traj.states))
    assert not present[:100].any() and present[101:110].any() and not present[190:200].any()  # gaps exist
    env = RespParallelEnv(GAPS, GAPS_PARAMS)
    obs, _ = env.reset(options={"key": jax.random.split(key, 1)[0]})
    times = []
    while env.agents:
        t = int(env.core_state.time)
        times.append(t)
        names = {f"agent_{ids[t, s]}": s for s in np.nonzero(present[t])[0]}
        assert set(env.agents) == set(names), t
        for a, s in names.items():
            np.testing.assert_allclose(obs[a][:4], states[t, s], atol=1e-4)
        obs, rewards, terms, truncs, _ = env.step({})
    assert times[0] == 100 and int(env.core_state.time) == GAPS_PARAMS.horizon
    assert np.diff(times).max() > 1  # the empty stretch was skipped inside one step


def test_episode_agent_cap_bounds_arrivals():
    import dataclasses

    params = dataclasses.replace(GAPS_PARAMS, max_episode_agents=1)
    env = RespParallelEnv(GAPS, params)
    assert env.possible_agents == ["agent_0"]
    env.reset(seed=0)
    seen = set(env.agents)
    while env.agents:
        obs, *_ = env.step({})
        seen |= set(obs)
    assert seen == {"agent_0"} and int(env.core_state.time) == params.horizon


def test_fast_forward_without_the_filter_equals_stepping_with_it():
    """``advance_to_arrival`` steps the empty stretch with the filter off (it keeps the filter out of the
    episode-start program): the state and observation it reaches equal those of stepping the full, filtered step
    one step at a time from the same empty scene, bit for bit."""
    import dataclasses

    from resp_env.env import reset, step
    from resp_env.rollout import step_key_stream, step_keys
    from resp_env.spaces import action_size
    from wrappers.host import advance_to_arrival

    filtered = dataclasses.replace(GAPS_PARAMS, use_filter=True)
    key = jax.random.PRNGKey(3)
    state, obs = reset(key, filtered, GAPS)
    stream = step_key_stream(key)
    assert not bool(state.present.any())
    fast, fast_obs, spawned, _ = jax.jit(advance_to_arrival, static_argnums=5)(
        stream, state, obs, state.present, state.agent_id, filtered)
    width = action_size(filtered)
    idle = np.zeros((filtered.max_agents, width) if width > 1 else filtered.max_agents, np.float32)
    filtered_step = jax.jit(step, static_argnums=3)
    while not bool(state.present.any()) and int(state.time) < filtered.horizon:
        state, obs, *_ = filtered_step(step_keys(stream, state.time)[1], state, idle, filtered)
    assert int(fast.time) == int(state.time) > 1 and bool(spawned.any())
    jax.tree.map(np.testing.assert_array_equal, fast, state)
    np.testing.assert_array_equal(fast_obs, obs)
