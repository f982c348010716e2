"""The Stable-Baselines3 face (``wrappers.sb3``; skipped without the optional ``sb3`` extra): the SB3 ``VecEnv`` over the
JAX ego vector env is step for step SB3's own ``DummyVecEnv`` over ``gymnasium.make(id)`` (the reference: obs,
rewards, dones, ``terminal_observation``, ``TimeLimit.truncated``), passes SB3's ``VecCheckNan``, works under
``VecMonitor`` / ``VecNormalize`` and trains a few PPO updates. The configuration is tests/test_vector_autoreset.py's
(a 12-step horizon, so 40 steps cross several episode ends), whose compiled steps it shares."""

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import gymnasium  # noqa: E402
from stable_baselines3.common.vec_env import DummyVecEnv, VecCheckNan, VecMonitor, VecNormalize  # noqa: E402

import wrappers  # noqa: E402, F401  (registers the ids)
from test_vector_autoreset import ATOL, CONFIG, ENV_ID, N_ENVS, SEED, actions  # noqa: E402
from wrappers.sb3 import SB3VecEnv, make_sb3_vec_env, per_env_infos  # noqa: E402


def fast():
    return make_sb3_vec_env(ENV_ID, num_envs=N_ENVS, seed=SEED, **CONFIG)


def test_the_sb3_vec_env_is_sb3s_dummy_vec_env():
    env = fast()
    ref = DummyVecEnv([lambda: gymnasium.make(ENV_ID, **CONFIG) for _ in range(N_ENVS)])
    ref.seed(SEED)
    assert env.observation_space == ref.observation_space and env.action_space == ref.action_space
    np.testing.assert_allclose(env.reset(), ref.reset(), atol=ATOL)
    ends = 0
    for t, action in enumerate(actions()):
        env.step_async(action)
        obs, rewards, dones, infos = env.step_wait()
        ref_obs, ref_rewards, ref_dones, ref_infos = ref.step(action)
        np.testing.assert_allclose(obs, ref_obs, atol=ATOL, err_msg=f"step {t}")
        np.testing.assert_allclose(rewards, ref_rewards, atol=ATOL, err_msg=f"step {t}")
        np.testing.assert_array_equal(dones, ref_dones, err_msg=f"step {t}")
        assert obs.dtype == np.float32 and rewards.dtype == np.float32 and dones.dtype == bool
        assert isinstance(infos, list) and len(infos) == N_ENVS
        for b in range(N_ENVS):
            assert ("terminal_observation" in infos[b]) == bool(dones[b])
            if dones[b]:
                np.testing.assert_allclose(infos[b]["terminal_observation"], ref_infos[b]["terminal_observation"],
                                           atol=ATOL)
                assert infos[b]["TimeLimit.truncated"] == ref_infos[b]["TimeLimit.truncated"]
            assert infos[b]["gamma"] == pytest.approx(ref_infos[b]["gamma"], rel=1e-5)
        ends += int(dones.sum())
    assert ends >= 2 * N_ENVS


def test_the_vec_env_api():
    env = fast()
    env.reset()
    assert env.get_attr("num_envs") == [N_ENVS] * N_ENVS and env.get_attr("render_mode", [1]) == [None]
    assert env.env_is_wrapped(gymnasium.Wrapper) == [False] * N_ENVS and env.has_attr("params")
    env.set_attr("tag", "x")
    assert env.get_attr("tag", 0) == ["x"]
    with pytest.raises(ValueError, match="share one configuration"):
        env.set_attr("tag", "y", indices=[0])
    obs, _ = env.env_method("reset", seed=SEED)[0]
    assert obs.shape == (N_ENVS,) + env.observation_space.shape
    assert env.seed(5) == [5 + b for b in range(N_ENVS)]
    np.testing.assert_allclose(env.reset()[1], fast().venv.reset(seed=6)[0][0], atol=ATOL)  # env 1 got seed 6
    env.set_options({"scene": None})
    with pytest.raises(ValueError, match="reset options"):
        env.reset()
    with pytest.raises(ValueError, match="SAME_STEP"):
        SB3VecEnv(gymnasium.make_vec(ENV_ID, num_envs=2, vectorization_mode="vector_entry_point",
                                     autoreset_mode="next_step", **CONFIG))
    masked = per_env_infos({"a": np.arange(2), "b": {"c": np.ones(2)}, "_b": np.array([True, False])}, 2)
    assert masked == [{"a": 0, "b": {"c": 1.0}}, {"a": 1}]


def test_monitor_normalize_and_ppo_run_on_it():
    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy

    env = VecNormalize(VecMonitor(VecCheckNan(fast(), raise_exception=True)))
    env.reset()
    returns, sums = [], np.zeros(N_ENVS)
    for action in actions():
        _, _, dones, infos = env.step(action)
        sums += env.get_original_reward()
        for b in np.nonzero(dones)[0]:
            returns.append((infos[b]["episode"]["r"], sums[b]))
            sums[b] = 0.0
    assert len(returns) >= 2 * N_ENVS
    np.testing.assert_allclose(*np.array(returns).T, atol=1e-3)  # VecMonitor's return = the summed raw rewards
    model = PPO("MlpPolicy", env, n_steps=16, batch_size=24, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=2 * 16 * N_ENVS)
    assert model.num_timesteps == 2 * 16 * N_ENVS
    mean, _ = evaluate_policy(model, env, n_eval_episodes=N_ENVS, warn=False)
    assert np.isfinite(mean)
