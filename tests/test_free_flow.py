"""The ``free_flow`` desired policy: its profile is fitted on free-flow training rows of a recording the test writes
(cars alone on a road that slows them through a bend), it reproduces their free-flow driving, it is causal (the
future, the other agents and the agent's own recent acceleration do not change it), and it is the default
transformer recipe's desired policy."""

import dataclasses

import numpy as np
import pytest

from resp_env.desired import desired_control
from resp_env.free_flow import FreeFlowProfile
from training.transformer.baselines import constant_velocity
from training.data.cache import save_scene_set
from training.data.export import export_rollout
from training.data.desired import with_free_flow
from training.data.free_flow import FreeFlowConfig, fit_free_flow, free_flow_rows, free_flow_speeds
from training.data.interaction import read_scenario
from training.data.scenes import SceneConfig, build_scene_set
from training.data.split import SplitConfig
from training.data.loading import cache_desired, load_split
from training.transformer.evaluate import rollout_config
from training.transformer.rollout import follow_desired

DT = 0.1
GAIN, LOOKAHEAD = 1.0, 1.0  # the drivers' own law: a = GAIN (v_road(x + v LOOKAHEAD) - v)
N_CARS, ENTRY_EVERY, N_FRAMES = 8, 80, 760


def road_speed(x):
    """10 m/s, slowing to 5 m/s over 0 < x < 20 m (a bend) and back."""
    return 10.0 - 5.0 * np.exp(-(((x - 10.0) / 8.0) ** 2))


def _drive(start_x: float, lane_y: float, frames: int) -> np.ndarray:
    state = np.array([start_x, lane_y, road_speed(start_x), 0.0])
    out = np.zeros((frames, 4))
    for t in range(frames):
        out[t] = state
        v = state[2]
        a = GAIN * (road_speed(state[0] + v * LOOKAHEAD) - v)
        state = np.array([state[0] + v * DT + 0.5 * a * DT**2, lane_y, v + a * DT, 0.0])
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """N_CARS cars, each alone on the road (8 s apart), plus a follower 12 m behind car 0 (never free flow)."""
    n_agents = N_CARS + 1
    states = np.zeros((N_FRAMES, n_agents, 4))
    present = np.zeros((N_FRAMES, n_agents), bool)
    for i in range(N_CARS):
        t0 = i * ENTRY_EVERY
        track = _drive(-60.0, 0.0, N_FRAMES - t0)
        inside = track[:, 0] < 80.0
        states[t0:, i] = track
        present[t0:, i] = inside
    follower = _drive(-72.0, 0.0, N_FRAMES)
    states[:, N_CARS] = follower
    present[:, N_CARS] = follower[:, 0] < 68.0
    root = tmp_path_factory.mktemp("freeflow")
    export_rollout(root, "road", states, present, list(range(1, n_agents + 1)), np.full(n_agents, 4.5),
                   np.full(n_agents, 1.8), np.zeros(n_agents, int))
    table, summary = read_scenario(root, "road")
    scene_set = build_scene_set(table, summary, SceneConfig(n_max=3, history=10, horizon=30),
                                SplitConfig(block_frames=100, seed=0))
    return root, scene_set


def test_free_flow_rows_exclude_the_follower(recording):
    _, scene_set = recording
    free = free_flow_rows(scene_set, FreeFlowConfig())
    track_id = scene_set.table.track_id[scene_set.table.track]
    assert free.sum() > 200
    assert not free[track_id == str(N_CARS + 1)].any()  # the follower always has car 1 ahead
    assert free[track_id == "2"].any()


def test_fit_recovers_the_road_speed_and_the_drivers_gain(recording):
    _, scene_set = recording
    profile = fit_free_flow(scene_set)
    # the cell medians lag the road a little, so the fit may trade lookahead for gain: an equivalent law
    assert profile.lookahead_s in (0.5, 1.0) and 0.5 < profile.gain < 2.5, profile.fit["trials"]
    heading = np.zeros(3)
    cell = profile.cell_speed(np.array([[-30.0, 0.0], [10.0, 0.0], [50.0, 0.0]]), heading)
    lone = _drive(-60.0, 0.0, 200)  # the speed a lone driver keeps there
    np.testing.assert_allclose(cell, np.interp([-30.0, 10.0, 50.0], lone[:, 0], lone[:, 2]), atol=0.5)
    assert profile.fit["long_rmse"] < 0.5 * profile.fit["long_rmse_constant_velocity"]
    # Unknown places (another intersection): the global free-flow speed, capped in a turn.
    far = profile.desired_speed(np.array([[500.0, 500.0]] * 2), np.zeros(2), np.full(2, 8.0), np.array([0.0, 0.5]))
    assert far[0] == profile.global_speed and far[1] < far[0]
    again = FreeFlowProfile.from_json(profile.to_json())
    np.testing.assert_array_equal(again.speeds, profile.speeds)
    assert again.gain == profile.gain


def test_following_free_flow_reproduces_free_driving(recording, tmp_path):
    _, scene_set = recording
    cache = save_scene_set(scene_set, tmp_path / "road.npz")
    samples, settings = load_split(cache, "test", "free_flow")
    assert settings["desired"] == "free_flow" and settings["desired_gain"] == pytest.approx(fit_free_flow(scene_set).gain)
    # "all": the whole cache (a model trained on another recording), train and test scenes together
    assert load_split(cache, "all")[1]["n_scenes"] == scene_set.n_scenes == len(scene_set.indices("train")) + len(samples.present)
    # scenes whose ego drives through the bend alone: only the lone cars (not the follower)
    track_id = scene_set.table.track_id[scene_set.table.track[scene_set.scene_rows[scene_set.indices("test"), 0]]]
    x_world = samples.ego_origin[:, 0]
    keep = (track_id != str(N_CARS + 1)) & (x_world > -20) & (x_world < 20) & samples.future_mask[:, -1, 0]
    assert keep.sum() >= 5
    sub = _index(samples, keep)
    pred = follow_desired(sub, 30, rollout_config(settings, cache_desired(cache, "free_flow")))[:, 0, :, 0]
    cv = constant_velocity(sub, 30, DT)[:, 0, :, 0]
    truth = sub.future[:, :, 0]
    ade = np.linalg.norm(pred - truth, axis=-1).mean()
    ade_cv = np.linalg.norm(cv - truth, axis=-1).mean()
    assert ade < 0.35 * ade_cv, (ade, ade_cv)


def _index(x, keep):
    if x is None:  # optional fields (e.g. SceneSample.path without routes)
        return None
    if dataclasses.is_dataclass(x) or hasattr(x, "__dataclass_fields__"):
        return type(x)(**{f.name: _index(getattr(x, f.name), keep) for f in dataclasses.fields(x)})
    return np.asarray(x)[keep]


def test_free_flow_is_causal_and_ego_only(recording):
    _, scene_set = recording
    profile = fit_free_flow(scene_set)
    samples = scene_set.samples(indices=scene_set.indices("test")[:16])
    base = with_free_flow(samples, profile)
    changed = dataclasses.replace(
        samples,
        future=samples.future + 3.0,  # another future
        states=samples.states.copy(),
        desired=dataclasses.replace(samples.desired, recent_accel=samples.desired.recent_accel + 2.0),
    )
    changed.states[:, 1:] += np.array([1.5, -2.0, 0.7, 0.3], np.float32)  # other agents elsewhere
    other = with_free_flow(changed, profile)
    np.testing.assert_array_equal(free_flow_speeds(profile, changed)[:, 0], free_flow_speeds(profile, samples)[:, 0])
    np.testing.assert_allclose(other.u_des[:, 0], base.u_des[:, 0], atol=1e-6)
    # the policy never reads recent_accel: only speed, heading, yaw rate and the road's speed
    u = np.asarray(desired_control("free_flow", samples.states, base.desired, profile.gain))
    u2 = np.asarray(desired_control("free_flow", samples.states, dataclasses.replace(
        base.desired, recent_accel=base.desired.recent_accel * 0 + 9.0), profile.gain))
    np.testing.assert_array_equal(u, u2)


def test_default_transformer_recipe_uses_free_flow():
    from agents.transformer_cvae import TransformerCVAEConfig
    from training.transformer.train import RECOMMENDED

    assert TransformerCVAEConfig.quick(**RECOMMENDED["model"]).desired == "free_flow"


def test_a_free_flow_cache_stores_its_profile_and_matches_relabelling(recording, tmp_path):
    root, scene_set = recording
    table, summary = read_scenario(root, "road")
    built = build_scene_set(table, summary, SceneConfig(n_max=3, history=10, horizon=30, desired_policy="free_flow"),
                            SplitConfig(block_frames=100, seed=0))
    assert FreeFlowProfile.from_json(built.metadata["free_flow_profile"]).gain == pytest.approx(fit_free_flow(scene_set).gain)
    idx = built.indices("test")[:20]
    np.testing.assert_allclose(built.samples(indices=idx).u_des,
                               with_free_flow(scene_set.samples(indices=idx), fit_free_flow(scene_set)).u_des, atol=1e-6)
