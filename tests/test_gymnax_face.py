"""The gymnax face (``wrappers.gymnax``, the ``rl`` extra): the same episodes as the Gymnasium id, auto-reset,
spaces, a traced step limit, and a gymnax-based loop (jit, vmap, scan) running on it unchanged."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

gymnax = pytest.importorskip("gymnax")

from wrappers.gymnax import RespGymnaxEnv, make  # noqa: E402
from wrappers.host import episode_keys_of_seeds  # noqa: E402

ENV_ID = "resp/Corridor-v0"
KEYWORDS = {"max_cycles": 40, "n_agents": 3}


@pytest.fixture(scope="module")
def face():
    env, env_params = make(ENV_ID, **KEYWORDS)
    return env, env_params, jax.jit(env.reset), jax.jit(env.step)


def test_is_a_gymnax_environment_with_the_ids_spaces(face):
    import gymnasium

    import wrappers  # noqa: F401

    env, env_params, _, _ = face
    assert isinstance(env, gymnax.environments.environment.Environment) and isinstance(env, RespGymnaxEnv)
    assert env_params.max_steps_in_episode == 40 and env.num_actions == 1
    reference = gymnasium.make(ENV_ID, **KEYWORDS)
    obs_space, act_space = env.observation_space(env_params), env.action_space(env_params)
    np.testing.assert_array_equal(np.asarray(obs_space.low), reference.observation_space.low)
    np.testing.assert_array_equal(np.asarray(obs_space.high), reference.observation_space.high)
    assert act_space.shape == (1,) and float(act_space.low[0]) == -1.0 and float(act_space.high[0]) == 1.0
    with pytest.raises(ValueError, match="unknown env id"):
        make("resp/Nothing-v0")


# Slow marker (issue 33, session 12): a whole episode of both faces stepped from Python (about 25 s cold); the
# traced step limit and the gymnax loop stay in the default suite. Assertions unchanged.
@pytest.mark.slow
def test_plays_the_gymnasium_ids_episode_of_a_seed_and_auto_resets(face):
    import gymnasium

    import wrappers  # noqa: F401

    env, env_params, reset, step = face
    reference = gymnasium.make(ENV_ID, **KEYWORDS)
    seed = 7
    ref_obs, _ = reference.reset(seed=seed)
    obs, state = reset(episode_keys_of_seeds([seed])[1][0], env_params)
    np.testing.assert_allclose(np.asarray(obs), ref_obs, atol=1e-6)
    assert env.observation_space(env_params).contains(obs)
    actions = np.linspace(-1, 1, 40, dtype=np.float32)
    done = False
    for t, a in enumerate(actions):
        ref_obs, ref_reward, terminated, truncated, _ = reference.step(np.array([a]))
        obs, state, reward, done, info = step(jax.random.PRNGKey(t), state, jnp.array([a]), env_params)
        np.testing.assert_allclose(float(reward), ref_reward, rtol=1e-5, atol=1e-5)
        assert bool(done) == (terminated or truncated)
        assert bool(info["terminated"]) == terminated
        if terminated or truncated:
            break
        np.testing.assert_allclose(np.asarray(obs), ref_obs, atol=1e-5)
    assert bool(done), "the ego's episode should end within the 40-step limit"
    # gymnax's step auto-resets: the state after the end is a fresh episode at time 0.
    assert int(state.time) == 0


def test_step_limit_is_traced_and_a_gymnax_loop_runs_unchanged(face):
    env, env_params, reset, step = face
    short = env_params.replace(max_steps_in_episode=3)
    _, state = reset(jax.random.PRNGKey(0), short)
    for t in range(3):
        _, state, _, done, info = step(jax.random.PRNGKey(t), state, jnp.zeros(1), short)
    assert bool(done) and int(state.time) == 0  # ended by the limit, reset by gymnax
    # The loop a gymnax trainer writes: vmap over environments, scan over steps, random actions from the space.

    def rollout(key):
        obs, state = env.reset(key, env_params)

        def body(carry, k):
            state = carry
            a = env.action_space(env_params).sample(k)
            obs, state, reward, done, _ = env.step(k, state, a, env_params)
            return state, (reward, done)

        _, (rewards, dones) = jax.lax.scan(body, state, jax.random.split(key, 50))
        return rewards, dones

    rewards, dones = jax.jit(jax.vmap(rollout))(jax.random.split(jax.random.PRNGKey(1), 4))
    assert rewards.shape == (4, 50) and np.isfinite(np.asarray(rewards)).all() and np.asarray(dones).any()
