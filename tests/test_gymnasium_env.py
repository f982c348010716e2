"""The Gymnasium face (``wrappers.gymnasium_env``, ``wrappers.registration``): registered ids pass ``check_env``, a
seed gives one episode, the single-agent view is the PettingZoo env's ego step by step, ``make_vec`` is ``make``,
and ``gymnasium.make`` works in a fresh interpreter. ``check_env`` runs the corridor with the filter on and the
intersection (arrivals) with it off; the other tests share one small corridor with the filter off (the wiring they
check is the same; its step compiles in seconds), so the module compiles each configuration's steps once."""

import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import wrappers
from resp_env.observation import OBS_NEIGHBOUR, OBS_OWN
from wrappers.host import INFO_KEYS
from scenarios import make_scenario
from wrappers.pettingzoo_env import RespParallelEnv

REPO = Path(__file__).resolve().parents[1]
INTERSECTION = dict(max_agents=4, arrival_rate=0.5)
CONFIGS = {
    "resp/Corridor-v0": dict(n_agents=3, max_cycles=60),
    # Arrivals and the fast-forward to the first one are what the intersection adds; its filter is the corridor's.
    "resp/Intersection-v0": dict(INTERSECTION, params=make_scenario("intersection", **INTERSECTION).default_params(
        horizon=40, use_filter=False, max_episode_agents=32)),
    # The priority task with its own settings (conflict-point filter, priorities, the team's whole episode).
    "resp/PriorityIntersection-v0": dict(INTERSECTION, max_cycles=40),
    # The merge adds geometry and its arrivals; its filter is checked in tests/test_merge.py.
    "resp/Merge-v0": dict(max_agents=4, params=make_scenario("merge", max_agents=4).default_params(
        horizon=40, use_filter=False, max_episode_agents=32)),
}
SLOW_IDS = {"resp/PriorityIntersection-v0"}  # its conflict-point step compiles for a minute (issue 33)
CORRIDOR = "resp/Corridor-v0"
FAST = dict(n_agents=3, params=make_scenario("corridor", n_agents=3).default_params(horizon=60, use_filter=False))
# Batched and single solves of the same scene agree to float32 rounding, which 60 steps of dynamics amplify.
ATOL = 1e-4


def make(env_id=CORRIDOR, **kw):
    return gymnasium.make(env_id, **{**(FAST if env_id == CORRIDOR else CONFIGS[env_id]), **kw})


def run(env, seed, n_steps, actions=None):
    """``(observations, rewards, flags, infos)`` of one episode from ``reset(seed)`` (at most ``n_steps``)."""
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, (False, False), info)]
    rng = np.random.default_rng(seed)
    for t in range(n_steps):
        action = rng.uniform(-1, 1, (1,)).astype(np.float32) if actions is None else actions[t]
        obs, reward, terminated, truncated, info = env.step(action)
        out.append((obs, reward, (terminated, truncated), info))
        if terminated or truncated:
            break
    return out


def test_ids_are_registered_with_their_spaces():
    assert set(wrappers.ENV_IDS) == set(CONFIGS) <= set(gymnasium.registry)
    env = make()
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
    assert env.observation_space.shape == (OBS_OWN + OBS_NEIGHBOUR * env.unwrapped.params.n_neighbours,)
    raw = make(action_scale="gamma").unwrapped.action_space
    assert (raw.low[0], raw.high[0]) == env.unwrapped.params.gamma_action_range


@pytest.mark.parametrize("env_id", [pytest.param(i, marks=pytest.mark.slow) if i in SLOW_IDS else i for i in sorted(CONFIGS)])
def test_check_env(env_id):
    env = gymnasium.make(env_id, render_mode="rgb_array", **CONFIGS[env_id])
    check_env(env.unwrapped)
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape[2] == 3


def test_same_seed_same_episode():
    env = make()
    first, again, other = run(env, 4, 30), run(env, 4, 30), run(env, 5, 30)
    for a, b in zip(first, again):
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1:3] == b[1:3]
    assert not np.array_equal(first[0][0], other[0][0])


def test_the_single_agent_view_is_the_pettingzoo_ego():
    env = make()
    core = env.unwrapped
    pz = RespParallelEnv(core.scenario, core.params)  # other agents left out of the actions act with their law
    obs, info = env.reset(seed=2)
    pz_obs, pz_infos = pz.reset(seed=2)
    ego = f"agent_{info['agent_id']}"
    assert ego == "agent_0" and set(info) == set(INFO_KEYS) == set(pz_infos[ego])  # the first arrival
    np.testing.assert_array_equal(obs, pz_obs[ego])
    rng = np.random.default_rng(0)
    for _ in range(FAST["params"].horizon):
        action = rng.uniform(-1, 1, (1,)).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        pz_obs, rewards, terms, truncs, infos = pz.step({ego: action})
        np.testing.assert_allclose(obs, pz_obs[ego], atol=ATOL)
        assert reward == pytest.approx(rewards[ego], abs=ATOL)
        assert (terminated, truncated) == (terms[ego], truncs[ego])
        for key in INFO_KEYS:
            np.testing.assert_allclose(info[key], infos[ego][key], atol=ATOL, err_msg=key)
        if terminated or truncated:
            break
    assert terminated or truncated


def test_make_vec_is_make():
    n_envs, seed = 3, 7
    vec = gymnasium.make_vec(CORRIDOR, num_envs=n_envs, vectorization_mode="vector_entry_point", **FAST)
    assert type(vec).__name__ == "EgoVectorEnv" and vec.single_action_space == make().action_space
    obs, infos = vec.reset(seed=seed)
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1, 1, (FAST["params"].horizon, n_envs, 1)).astype(np.float32)
    singles = [run(make(), seed + b, len(actions), actions[:, b]) for b in range(n_envs)]
    for b in range(n_envs):
        np.testing.assert_allclose(obs[b], singles[b][0][0], atol=ATOL)
    live = np.ones(n_envs, bool)
    for t in range(len(actions)):
        obs, rewards, terminated, truncated, infos = vec.step(actions[t])
        for b in np.nonzero(live)[0]:
            s_obs, s_reward, s_flags, s_info = singles[b][t + 1]
            seen = infos["final_obs"][b] if infos["_final_obs"][b] else obs[b]
            np.testing.assert_allclose(seen, s_obs, atol=ATOL)
            assert rewards[b] == pytest.approx(s_reward, abs=ATOL)
            assert (terminated[b], truncated[b]) == s_flags
            assert infos["gamma"][b] == pytest.approx(s_info["gamma"], rel=1e-5)
        live &= ~infos["done"]
        if not live.any():
            break
    assert not live.any()  # every env ended its first episode, and the vector env reset it in the same step
    sync = gymnasium.make_vec(CORRIDOR, num_envs=2, vectorization_mode="sync", **FAST)
    obs, _ = sync.reset(seed=seed)
    np.testing.assert_allclose(obs, np.stack([singles[0][0][0], singles[1][0][0]]), atol=ATOL)
    sync.step(actions[0, :2])


def test_other_agents_gamma_sources():
    from agents.policies import FixedGammaPolicy
    from wrappers.population import load_population

    params = make().unwrapped.params
    assert load_population("law", params) is None
    assert load_population("fixed:2.5", params) == FixedGammaPolicy(2.5) == load_population(2.5, params)
    with pytest.raises(ValueError, match="acts in 'control' mode"):
        load_population("desired", params)


def test_bad_reset_options_and_ego_slot_are_refused():
    env = make().unwrapped
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(seed=0, options={"sceen": None})
    with pytest.raises(ValueError, match="ego_slot 9"):
        make(ego_slot=9)


def test_gymnasium_make_in_a_fresh_interpreter_and_the_entry_point():
    script = textwrap.dedent(
        """
        import gymnasium
        env = gymnasium.make("wrappers:resp/Intersection-v0", max_agents=4)
        print(env.spec.id, env.action_space.shape)
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["resp/Intersection-v0", "(1,)"]
    # Gymnasium versions with plugin loading call the pyproject's entry point (1.x loads none).
    declared = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["entry-points"]["gymnasium.envs"]
    assert declared == {"resp": "wrappers.registration:register_envs"}


def test_fork_after_jax_is_a_clear_error_not_a_deadlock():
    script = textwrap.dedent(
        """
        import multiprocessing as mp
        import jax.numpy as jnp
        import wrappers
        from wrappers.multiprocess import ForkedJaxError, check_fork_safe

        def child(queue):
            try:
                check_fork_safe("the child's env")
                queue.put("no error")
            except ForkedJaxError as err:
                queue.put(f"ForkedJaxError: {err}")

        ctx = mp.get_context("fork")
        for start_jax in (False, True):
            if start_jax:
                jnp.zeros(1).block_until_ready()
            queue = ctx.Queue()
            proc = ctx.Process(target=child, args=(queue,))
            proc.start()
            print(queue.get(timeout=60)[:42])
            proc.join()
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == ["no error", "ForkedJaxError: the child's env cannot run"]


@pytest.mark.slow
def test_others_act_with_a_trained_responsibility_policy(tmp_path):
    import jax

    from agents.checkpoint import save_model
    from agents.policies import ResponsibilityCVAEPolicy
    from agents.transformer_cvae import TransformerCVAE, TransformerCVAEConfig

    tiny = dict(n_layers=1, n_heads=1, embed=8, hidden=8, latent=2, history_steps=3)
    stem = save_model(tmp_path / "run", TransformerCVAE(TransformerCVAEConfig(**tiny), jax.random.PRNGKey(0)))
    learned = gymnasium.make(CORRIDOR, others=str(stem), **CONFIGS[CORRIDOR])
    assert isinstance(learned.unwrapped.core.population, ResponsibilityCVAEPolicy)
    law = gymnasium.make(CORRIDOR, **CONFIGS[CORRIDOR])
    actions = np.zeros((20, 1), np.float32)
    ours, theirs = run(learned, 1, 20, actions), run(law, 1, 20, actions)
    assert all(np.isfinite(step[0]).all() for step in ours)
    np.testing.assert_array_equal(ours[0][0][:10], theirs[0][0][:10])  # the same scene ...
    assert any(not np.allclose(a[3]["u_safe"], b[3]["u_safe"]) for a, b in zip(ours, theirs))  # ... other gammas


@pytest.mark.slow
def test_check_env_intersection_default_configuration():
    """The intersection as a user makes it (no config, the filter on; the corridor's filter is on above)."""
    check_env(gymnasium.make("resp/Intersection-v0").unwrapped)
