"""One desired-policy object (``resp_env.desired.DesiredPolicy``): it names u_des for the env, the data, the
rollouts and the replays, a model carries it whole (``model.desired``), a free_flow model replays with its own
road, and a learned ``learned:RUN`` policy runs inside the env step (float32; tolerances 1e-5)."""

from __future__ import annotations

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.checkpoint import save_model
from agents.desired_model import DesiredModel, DesiredModelConfig, desired_policy, desired_policy_from_dict
from agents.policies import FixedGammaPolicy, load_policy
from agents.transformer_cvae import TransformerCVAE, TransformerCVAEConfig
from resp_env.desired import DesiredPolicy
from resp_env.env import desired_controls, reset, step
from resp_env.env_types import EnvParams
from resp_env.free_flow import FreeFlowProfile
from resp_env.types import Scene
from training.counterfactual.replay import policy_desired, replay_params, with_road_speeds
from training.counterfactual.replay_scene import ReplayScene


def road(gain: float = 0.7) -> FreeFlowProfile:
    """A 4 x 4 grid of 5 m cells from (-10, -10), one heading bin: 6 m/s where x < 0, 9 m/s where x >= 0."""
    speeds = np.where(np.arange(4)[:, None, None] < 2, 6.0, 9.0) * np.ones((4, 4, 1))
    return FreeFlowProfile(origin=(-10.0, -10.0), cell_m=5.0, heading_bins=1, speeds=speeds, global_speed=4.0,
                           lat_accel_max=2.0, gain=gain, lookahead_s=0.0)


def two_agents(route_dx: float = 30.0) -> Scene:
    states = np.array([[-7.0, -2.0, 3.0, 0.0], [3.0, 4.0, 2.0, 0.0]], np.float32)
    route = np.stack([states[:, :2], states[:, :2] + [route_dx, 0.0]], 1).astype(np.float32)
    return Scene(states=states, present=np.ones(2, bool), radii=np.full(2, 0.5, np.float32), route=route,
                 desired_speed=np.array([5.0, 5.0], np.float32), u_des=np.zeros((2, 2), np.float32),
                 agent_id=np.arange(2, dtype=np.int32))


def test_desired_policy_is_one_hashable_record():
    profile = road()
    again = FreeFlowProfile.from_json(json.loads(json.dumps(profile.to_json())))
    policy = DesiredPolicy("free_flow", profile.gain, profile)
    same = DesiredPolicy("free_flow", profile.gain, again)  # another load of the same road
    assert policy == same and hash(policy) == hash(same)
    assert policy != DesiredPolicy("free_flow", profile.gain) and policy.without_profile() == DesiredPolicy("free_flow", profile.gain)
    assert hash(EnvParams(desired=policy)) == hash(EnvParams(desired=DesiredPolicy("free_flow", profile.gain, again)))
    assert desired_policy_from_dict(json.loads(json.dumps(policy.to_dict()))) == policy
    assert desired_policy("linear_feedback", 0.3) == DesiredPolicy("linear_feedback", 0.3)
    with pytest.raises(ValueError, match="unknown desired policy"):
        DesiredPolicy("lane_keeping")
    with pytest.raises(ValueError, match="road profile belongs to the free_flow"):
        DesiredPolicy("linear_feedback", 0.5, profile)


def test_env_looks_each_agents_target_speed_up_in_the_policy_road():
    profile = road()
    params = EnvParams(max_agents=2, use_filter=False, desired=DesiredPolicy("free_flow", profile.gain, profile))
    state, _ = reset(jax.random.PRNGKey(0), params, jax.tree_util.tree_map(jnp.asarray, two_agents()))
    u = np.asarray(desired_controls(state, params))
    # heading +x, no yaw rate: u = k (v_road - v) along x, with v_road 6 m/s at x = -7 and 9 m/s at x = 3
    np.testing.assert_allclose(u, [[0.7 * (6.0 - 3.0), 0.0], [0.7 * (9.0 - 2.0), 0.0]], atol=1e-5)
    plain = dataclasses.replace(params, desired=params.desired.without_profile())  # the scene's 5 m/s instead
    np.testing.assert_allclose(np.asarray(desired_controls(state, plain))[:, 0], [0.7 * 2.0, 0.7 * 3.0], atol=1e-5)


def test_a_free_flow_model_replays_with_its_own_road(tmp_path):
    profile = road(gain=0.9)
    config = TransformerCVAEConfig.quick(desired="free_flow", desired_gain=profile.gain, desired_profile=profile)
    assert TransformerCVAEConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    run = tmp_path / "run"
    run.mkdir()
    save_model(run / "model", TransformerCVAE(config, jax.random.PRNGKey(0)))
    policy = load_policy(str(run))
    assert policy.desired == DesiredPolicy("free_flow", 0.9, profile) == policy.model.desired
    # The scene is in a frame 10 m east of the world's: the road is looked up at world positions.
    scene = two_agents()
    replay = ReplayScene(scene=scene, labels=["a", "b"], dt=0.1, desired_gain=0.5, source="test",
                         frame=np.array([-3.0, 0.0, 0.0]))
    desired = policy_desired(policy, replay)
    held = with_road_speeds(replay, desired)
    np.testing.assert_allclose(held.scene.desired_speed, [6.0, 9.0])  # world x -10 and 0
    params = replay_params(replay, policy, 5)
    assert params.desired == DesiredPolicy("free_flow", 0.9)  # speeds held from the start: the scene's frame
    state, _ = reset(jax.random.PRNGKey(0), params, jax.tree_util.tree_map(jnp.asarray, held.scene))
    np.testing.assert_allclose(np.asarray(desired_controls(state, params))[:, 0], [0.9 * 3.0, 0.9 * 7.0], atol=1e-5)
    # A policy of no model replays on linear feedback at the scene's gain.
    assert policy_desired(FixedGammaPolicy(1.0), replay) == DesiredPolicy("linear_feedback", 0.5)
    # A run written before models stored their road: the run folder's free_flow.json is read back into it.
    header = json.loads((run / "model.json").read_text())
    header["config"].pop("desired_profile")
    (run / "model.json").write_text(json.dumps(header))
    profile.save(run / "free_flow.json")
    assert load_policy(str(run)).desired == DesiredPolicy("free_flow", 0.9, profile)


def test_a_learned_run_acts_inside_the_env_step(tmp_path):
    config = DesiredModelConfig(history_steps=4, hidden=8, depth=1)
    model = DesiredModel(config, jax.random.PRNGKey(1))
    last = model.layers[-1]
    model = eqx.tree_at(lambda m: (m.layers[-1].weight, m.layers[-1].bias), model,
                        (0.05 * jnp.ones_like(last.weight), jnp.array([0.3, -0.2])))  # not constant acceleration
    run = tmp_path / "desired"
    run.mkdir()
    save_model(run / "model", model)
    policy = desired_policy(f"learned:{run}")
    assert policy.history_steps == 4 and policy.spec == f"learned:{run}"
    params = EnvParams(max_agents=2, use_filter=False, desired=policy, horizon=20)
    state, _ = reset(jax.random.PRNGKey(0), params, jax.tree_util.tree_map(jnp.asarray, two_agents()))
    assert state.history.shape == (4, 2, 6) and np.asarray(state.history_mask).sum(0).tolist() == [1, 1]
    run_step = jax.jit(lambda s: step(jax.random.PRNGKey(1), s, jnp.ones(2), params)[0])
    for _ in range(5):
        state = run_step(state)
    assert np.asarray(state.history_mask).all()
    np.testing.assert_allclose(np.asarray(state.history[-1, :, 1:5]), np.asarray(state.states), atol=1e-6)
    from resp_env.features import recent_acceleration

    accel = recent_acceleration(state.history[..., 3:5], state.history_mask, config.recent_window, params.dt)
    expected = model(state.history, state.history_mask, accel)
    u = np.asarray(desired_controls(state, params))
    np.testing.assert_allclose(u, np.asarray(expected), atol=1e-5)
    assert np.abs(u - np.asarray(accel)).max() > 0.1  # the model's correction, not constant acceleration


def test_lane_following_pursues_the_route_back_onto_it():
    # A straight route along y = 0, an agent 1 m to its left heading +x at 4 m/s: the pursued point is
    # max(3 m, 1 s x 4 m/s) = 4 m ahead on the route, so u_des turns it right, towards the lane.
    scene = two_agents()
    states = np.array([[0.0, 1.0, 4.0, 0.0], [50.0, 50.0, 4.0, 0.0]], np.float32)
    route = np.stack([np.array([[-10.0, 0.0], [40.0, 0.0]]), np.array([[40.0, 50.0], [90.0, 50.0]])]).astype(np.float32)
    scene = dataclasses.replace(scene, states=states, route=route, desired_speed=np.full(2, 4.0, np.float32))
    params = EnvParams(max_agents=2, use_filter=False, desired=DesiredPolicy("lane_following", 1.0))
    state, _ = reset(jax.random.PRNGKey(0), params, jax.tree_util.tree_map(jnp.asarray, scene))
    u = np.asarray(desired_controls(state, params))
    psi = np.arctan2(-1.0, 4.0)
    np.testing.assert_allclose(u[0], [4.0 * np.cos(psi) - 4.0, 4.0 * np.sin(psi)], atol=1e-5)
    np.testing.assert_allclose(u[1], [0.0, 0.0], atol=1e-5)  # on its route: keep going
    with pytest.raises(ValueError, match="road profile belongs"):
        DesiredPolicy("constant_velocity", 0.5, road())
    from training.data.desired import with_desired
    from training.transformer.train import synthetic_scene_samples

    samples = synthetic_scene_samples(0, 2, n_agents=2, history=4, horizon=3)
    with pytest.raises(ValueError, match="build the cache with a map"):
        with_desired(samples, DesiredPolicy("lane_following", 1.0))
