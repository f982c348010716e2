"""The ego vector env (``make_vec(..., vectorization_mode="vector_entry_point")``) in both autoreset modes is, step for
step and across episode ends, Gymnasium's own ``SyncVectorEnv`` over ``gymnasium.make(id)`` in that mode (the
reference), and Gymnasium's vector wrappers (``NormalizeObservation``, ``RecordEpisodeStatistics``) run on it and
report what they report on the reference. One small corridor with the filter off and a 12-step horizon, so 40 steps
cross several episode ends (time limits and arrivals) in each environment."""

import gymnasium
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import NormalizeObservation, RecordEpisodeStatistics

import wrappers  # noqa: F401  (registers the ids)
from scenarios import make_scenario

ENV_ID = "resp/Corridor-v0"
CONFIG = dict(n_agents=3, params=make_scenario("corridor", n_agents=3).default_params(horizon=12, use_filter=False))
N_ENVS, N_STEPS, SEED = 3, 40, 11
# Batched and single solves of the same scene agree to float32 rounding (tests/test_gymnasium_env.py).
ATOL = 1e-4


def fast(mode, **kw):
    return gymnasium.make_vec(ENV_ID, num_envs=N_ENVS, vectorization_mode="vector_entry_point", autoreset_mode=mode,
                              **CONFIG, **kw)


def reference(mode):
    return gymnasium.make_vec(ENV_ID, num_envs=N_ENVS, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode},
                              **CONFIG)


def actions():
    return np.random.default_rng(0).uniform(-1, 1, (N_STEPS, N_ENVS, 1)).astype(np.float32)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP], ids=["next_step", "same_step"])
def test_the_vector_entry_point_is_gymnasiums_sync_vector_env(mode):
    env, ref = fast(mode), reference(mode)
    assert type(env).__name__ == "EgoVectorEnv" and env.metadata["autoreset_mode"] == mode
    obs, infos = env.reset(seed=SEED)
    ref_obs, ref_infos = ref.reset(seed=SEED)
    np.testing.assert_allclose(obs, ref_obs, atol=ATOL)
    ends = 0
    for t, action in enumerate(actions()):
        obs, rewards, terminated, truncated, infos = env.step(action)
        ref_obs, ref_rewards, ref_terminated, ref_truncated, ref_infos = ref.step(action)
        np.testing.assert_allclose(obs, ref_obs, atol=ATOL, err_msg=f"step {t}")
        np.testing.assert_allclose(rewards, ref_rewards, atol=ATOL, err_msg=f"step {t}")
        np.testing.assert_array_equal(terminated, ref_terminated, err_msg=f"step {t}")
        np.testing.assert_array_equal(truncated, ref_truncated, err_msg=f"step {t}")
        np.testing.assert_array_equal(infos["done"], terminated | truncated)
        if mode == AutoresetMode.SAME_STEP:
            np.testing.assert_array_equal(infos["_final_obs"], ref_infos.get("_final_obs", np.zeros(N_ENVS, bool)))
            for b in np.nonzero(infos["_final_obs"])[0]:
                np.testing.assert_allclose(infos["final_obs"][b], ref_infos["final_obs"][b], atol=ATOL)
        else:
            # the step after an end is the reset: the new ego's id and the reset's infos, as the reference reports
            np.testing.assert_array_equal(infos["agent_id"], ref_infos["agent_id"], err_msg=f"step {t}")
            np.testing.assert_array_equal(infos["active"], ref_infos["active"], err_msg=f"step {t}")
        ends += int((terminated | truncated).sum())
    assert ends >= 2 * N_ENVS  # several episode ends in every run, so the restarts were compared too


def test_bad_autoreset_mode_is_refused():
    with pytest.raises(ValueError, match="autoreset_mode"):
        fast(AutoresetMode.DISABLED)
    with pytest.raises(ValueError, match="autoreset_mode"):
        fast("every_step")
    assert fast("next_step").metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP], ids=["next_step", "same_step"])
def test_record_episode_statistics_counts_the_reference_episodes(mode):
    env, ref = RecordEpisodeStatistics(fast(mode)), RecordEpisodeStatistics(reference(mode))
    env.reset(seed=SEED)
    ref.reset(seed=SEED)
    for action in actions():
        *_, infos = env.step(action)
        *_, ref_infos = ref.step(action)
        assert ("episode" in infos) == ("episode" in ref_infos)
        if "episode" in infos:
            np.testing.assert_array_equal(infos["_episode"], ref_infos["_episode"])
            np.testing.assert_allclose(infos["episode"]["r"], ref_infos["episode"]["r"], atol=ATOL)
            np.testing.assert_array_equal(infos["episode"]["l"], ref_infos["episode"]["l"])
    assert env.episode_count == ref.episode_count >= 2 * N_ENVS
    np.testing.assert_allclose(np.asarray(env.return_queue), np.asarray(ref.return_queue), atol=ATOL)


def test_normalize_observation_runs_on_next_step_and_refuses_same_step():
    env, ref = NormalizeObservation(fast(AutoresetMode.NEXT_STEP)), NormalizeObservation(reference(AutoresetMode.NEXT_STEP))
    env.reset(seed=SEED)
    ref.reset(seed=SEED)
    for action in actions()[:15]:
        obs, *_ = env.step(action)
        ref.step(action)
        assert obs.dtype == np.float32 and np.isfinite(obs).all()
    assert env.obs_rms.count == ref.obs_rms.count > N_ENVS
    np.testing.assert_allclose(env.obs_rms.mean, ref.obs_rms.mean, atol=ATOL)
    np.testing.assert_allclose(env.obs_rms.var, ref.obs_rms.var, atol=ATOL, rtol=1e-3)
    with pytest.raises(ValueError, match="NEXT_STEP"):
        NormalizeObservation(fast(AutoresetMode.SAME_STEP))
