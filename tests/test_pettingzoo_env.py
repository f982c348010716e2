"""The PettingZoo wrapper: official API/seed/render tests, late arrivals, scene resets, agreement with the core."""

import warnings

import jax
import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test, render_test
from pettingzoo.utils.conversions import parallel_to_aec

from resp_env.observation import OBS_OWN
from resp_env.pettingzoo_env import RespParallelEnv
from resp_env.rollout import rollout_jit
from scenarios import make_scenario

# Same objects as tests/test_env.py (equal params hash equal, so compiled functions are reused).
CORRIDOR = make_scenario("corridor", n_agents=3)
CORRIDOR_PARAMS = CORRIDOR.default_params(horizon=120)
INTERSECTION = make_scenario("intersection", max_agents=6, arrival_rate=0.5)
INTERSECTION_PARAMS = INTERSECTION.default_params(horizon=120)


def corridor_env(render_mode=None, fixed_roster=False):
    return RespParallelEnv(CORRIDOR, CORRIDOR_PARAMS, render_mode=render_mode, fixed_roster=fixed_roster)


def intersection_env(render_mode=None, fixed_roster=False):
    return RespParallelEnv(INTERSECTION, INTERSECTION_PARAMS, render_mode=render_mode, fixed_roster=fixed_roster)


@pytest.mark.parametrize("make", [corridor_env, intersection_env], ids=["corridor", "intersection"])
@pytest.mark.parametrize("fixed_roster", [False, True], ids=["dynamic", "fixed"])
def test_parallel_api(make, fixed_roster):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        parallel_api_test(make(fixed_roster=fixed_roster), num_cycles=200)
    messages = {str(w.message) for w in caught}
    # possible_agents is an upper bound on arrivals, so PettingZoo may note that not all of them finished.
    messages.discard("No agents present but not all possible_agents are terminated or truncated")
    assert not any("given" in m for m in messages), messages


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
        # The rollout's default policy acts with the sampled gamma, which the observation carries.
        obs, rew, terms, truncs, infos = env.step({a: obs[a][10:11] for a in env.agents})
        for a, s in names.items():
            np.testing.assert_allclose(infos[a]["u_safe"], u_safe[t, s], atol=1e-4)
            np.testing.assert_allclose(rew[a], rewards[t, s], atol=1e-4)
        if not env.agents:
            break
