"""The vectorised API: the first episode of each environment is the rollout's, auto-reset starts the next one in
the same step, the gymnasium vector env (``wrappers.vector.RespVectorEnv``) returns the functional env's numbers
with per-env seeds, and observations lie in the spaces."""

import jax
import numpy as np
import pytest

from resp_env.env import reset
from resp_env.rollout import rollout_jit
from resp_env.vector import VectorEnv, compiled_vector
from scenarios import make_scenario
from wrappers.host import INFO_KEYS, episode_keys_of_seeds
from wrappers.vector import RespVectorEnv

# The rollout of tests/test_env.py (equal params hash equal, so compiled functions are reused within the module).
CORRIDOR = make_scenario("corridor", n_agents=3)
CORRIDOR_PARAMS = CORRIDOR.default_params(horizon=120)
N_ENVS, N_STEPS = 16, 120


def test_vector_env_replays_the_rollout_and_autoresets_in_the_same_step():
    key = jax.random.PRNGKey(0)
    _, traj = rollout_jit(key, CORRIDOR_PARAMS, CORRIDOR, None, N_ENVS, N_STEPS)
    venv = VectorEnv(scenario=CORRIDOR, params=CORRIDOR_PARAMS, n_envs=N_ENVS, action_scale="gamma")
    v_reset, v_step = compiled_vector(venv)
    vstate, obs = v_reset(key)
    assert venv.observation_space.contains(np.asarray(obs))
    ended = np.zeros(N_ENVS, bool)
    episode_done = np.asarray(traj.episode_done)
    n_reset = 0
    for t in range(N_STEPS):
        np.testing.assert_allclose(np.asarray(vstate.env.states)[~ended], np.asarray(traj.states[t])[~ended], atol=1e-4)
        before = vstate
        vstate, obs, rewards, terminated, truncated, info = v_step(vstate, vstate.env.gamma)
        live = ~ended
        np.testing.assert_allclose(np.asarray(rewards)[live], np.asarray(traj.rewards[t])[live], atol=1e-4)
        np.testing.assert_allclose(np.asarray(info.step.u_safe)[live], np.asarray(traj.u_safe[t])[live], atol=1e-4)
        np.testing.assert_array_equal(np.asarray(terminated)[live], np.asarray(traj.terminated[t])[live])
        done = np.asarray(info.done)
        np.testing.assert_array_equal(done[live], episode_done[t][live])
        for b in np.nonzero(done & live)[0]:
            # Reset in the same step: the next episode's start, from the key split off this env's carry.
            _, episode_key = jax.random.split(before.carry[b])
            state0, obs0 = reset(episode_key, CORRIDOR_PARAMS, CORRIDOR)
            np.testing.assert_allclose(np.asarray(obs[b]), np.asarray(obs0), atol=1e-5)
            assert int(vstate.env.time[b]) == 0
            np.testing.assert_array_equal(np.asarray(info.active[b]), np.asarray(state0.present))
            n_reset += 1
        ended |= done
        assert venv.observation_space.contains(np.asarray(obs))
    assert ended.all() and n_reset == N_ENVS  # every env finished its first episode within the horizon


@pytest.mark.slow  # issue 33: the default suite's budget
def test_gymnasium_vector_env_matches_the_functional_env():
    import gymnasium
    from gymnasium.vector import AutoresetMode

    n_envs = 4
    np_env = RespVectorEnv(CORRIDOR, CORRIDOR_PARAMS, n_envs=n_envs)
    assert isinstance(np_env, gymnasium.vector.VectorEnv)
    assert np_env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    assert np_env.single_action_space == gymnasium.spaces.Box(-1.0, 1.0, (CORRIDOR_PARAMS.max_agents,), np.float32)
    venv = VectorEnv(scenario=CORRIDOR, params=CORRIDOR_PARAMS, n_envs=n_envs)
    v_step = jax.jit(venv.step)
    seeds = [3, 9, 4, 7]
    obs, infos = np_env.reset(seed=seeds)
    assert set(INFO_KEYS) <= set(infos) and infos["active"].all() and (infos["agent_id"] >= 0).all()
    vstate, vobs = jax.jit(venv.reset_from)(episode_keys_of_seeds(seeds)[1])
    np.testing.assert_allclose(obs, np.asarray(vobs), rtol=1e-6)
    again, _ = np_env.reset(seed=3)  # an int seed gives environment b the seed 3 + b
    # (allclose: XLA's CPU kernels may round a batch's lanes differently in the last bit)
    np.testing.assert_allclose(again[0], obs[0], rtol=1e-6)
    np.testing.assert_allclose(again[1], np_env.reset(seed=[4, 0, 0, 0])[0][0], rtol=1e-6)
    obs, infos = np_env.reset(seed=seeds)
    assert infos["active"].shape == (n_envs, CORRIDOR_PARAMS.max_agents) and infos["active"].all()
    for _ in range(5):
        actions = np_env.action_space.sample()
        obs, rewards, terminated, truncated, infos = np_env.step(actions)
        vstate, vobs, vrewards, *_ = v_step(vstate, actions)
        np.testing.assert_allclose(obs, np.asarray(vobs), atol=1e-6)
        np.testing.assert_allclose(rewards, np.asarray(vrewards), atol=1e-6)
        assert rewards.shape == terminated.shape == truncated.shape == (n_envs, CORRIDOR_PARAMS.max_agents)
        assert np_env.observation_space.contains(obs)
    assert set(INFO_KEYS) <= set(infos) and {"final_obs", "_final_obs", "done"} <= set(infos)
    assert infos["collision"].shape == (n_envs, CORRIDOR_PARAMS.max_agents) and infos["min_distance"].shape == (n_envs,)
    with pytest.raises(ValueError, match="unknown reset option"):
        np_env.reset(seed=0, options={"scene": None})
