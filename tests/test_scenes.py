"""Scene builder, split and cache on exported simulator rollouts (fixtures written here, no real data)."""

import jax
import numpy as np
import pytest

from resp_env.desired import desired_control
from resp_env.features import ego_to_world, nearest_slots, observe_scene, rotate
from training.data.cache import CACHE_FORMAT_VERSION, load_scene_set, read_metadata, save_scene_set
from training.data.export import export_rollout, filtered_rollout
from training.data.interaction import read_scenario
from training.data.scenes import SceneConfig, build_scene_set
from training.data.split import SplitConfig
from resp_env.desired import DesiredPolicy

N_STEPS = 60
IDS = ["7", "8", "9", "P4", "11"]


@pytest.fixture(scope="module")
def rollout_dir(tmp_path_factory):
    """Four cars through a crossing and a pedestrian, with late arrivals, an early exit and a gap."""
    x0 = np.array([[-12.0, 0.3, 5.0, 0.0], [0.2, -12.0, 0.0, 5.0], [-25.0, -0.2, 6.0, 0.0],
                   [3.0, 6.0, -1.2, 0.1], [14.0, -0.4, -5.0, 0.0]])
    present = np.ones((N_STEPS, 5), bool)
    present[:8, 2] = False
    present[45:, 3] = False
    present[20:23, 4] = False  # a 3-frame gap in a track
    states, controls = filtered_rollout(x0, np.array([1.0, 0.3, 0.6, 2.0, 0.5]), np.full(5, 0.9), N_STEPS,
                                        present=present, desired_speed=6.0)
    root = tmp_path_factory.mktemp("interaction")
    export_rollout(root, "cross", states, present, [7, 8, 9, 4, 11], np.full(5, 4.5), np.full(5, 1.8),
                   np.array([0, 0, 0, 1, 0]), include_agent_type=False)
    return root, states, controls, present


SMALL = SceneConfig(n_max=4, history=6, horizon=5)
SMALL_SPLIT = SplitConfig(block_frames=20, seed=3)


@pytest.fixture(scope="module")
def scene_set(rollout_dir):
    root = rollout_dir[0]
    table, summary = read_scenario(root, "cross")
    return build_scene_set(table, summary, SMALL, SMALL_SPLIT)


def slot_agents(scene_set, idx):
    """(S, N) agent index in the rollout of each slot (-1 empty), and (S,) step t of each scene."""
    rows = scene_set.scene_rows[idx]
    tid = np.where(rows >= 0, scene_set.table.track_id[scene_set.table.track[np.maximum(rows, 0)]], "")
    agent = np.vectorize(lambda s: IDS.index(s) if s else -1)(tid)
    return agent, scene_set.table.frame[rows[:, 0]] - 1


def test_scenes_reproduce_simulated_states_controls_and_futures(rollout_dir, scene_set):
    _, states, controls, present = rollout_dir
    sample = scene_set.samples()
    agent, t = slot_agents(scene_set, np.arange(scene_set.n_scenes))
    filled = agent >= 0
    np.testing.assert_array_equal(sample.present, filled)
    sim = states[t[:, None], np.maximum(agent, 0)]  # (S, N, 4)
    world_pos = ego_to_world(sample.states[..., :2], sample.ego_origin[:, None], sample.ego_yaw[:, None])
    world_vel = rotate(sample.states[..., 2:], sample.ego_yaw[:, None])
    np.testing.assert_allclose(world_pos[filled], sim[filled][:, :2], atol=2e-4)
    np.testing.assert_allclose(world_vel[filled], sim[filled][:, 2:], atol=1e-4)
    # Controls: forward differences invert dynamics.step wherever the next frame exists.
    nxt = np.minimum(t + 1, N_STEPS - 1)
    has_next = filled & (t[:, None] + 1 < N_STEPS) & present[nxt[:, None], np.maximum(agent, 0)]
    world_u = rotate(sample.u, sample.ego_yaw[:, None])
    np.testing.assert_allclose(world_u[has_next], controls[t[:, None], np.maximum(agent, 0)][has_next], atol=2e-3)
    assert np.abs(controls).max() > 0.5  # the filter really acted, so the check above can fail
    # History masks follow presence (incl. the gap), and the future holds the next positions.
    for s in range(0, scene_set.n_scenes, 7):
        for n in np.flatnonzero(filled[s]):
            steps = t[s] + np.arange(-SMALL.history + 1, 1)
            expect = (steps >= 0) & present[np.clip(steps, 0, N_STEPS - 1), agent[s, n]]
            np.testing.assert_array_equal(sample.history_mask[s, :, n], expect)
            fsteps = t[s] + np.arange(1, SMALL.horizon + 1)
            fexpect = (fsteps < N_STEPS) & present[np.clip(fsteps, 0, N_STEPS - 1), agent[s, n]]
            np.testing.assert_array_equal(sample.future_mask[s, :, n], fexpect)
            fut = ego_to_world(sample.future[s, :, n], sample.ego_origin[s], sample.ego_yaw[s])
            np.testing.assert_allclose(fut[fexpect], states[fsteps[fexpect], agent[s, n], :2], atol=2e-4)
    assert scene_set.metadata["read"]["gaps"] == 1 and scene_set.metadata["read"]["gap_frames"] == 3


def test_scene_contents_follow_the_documented_conventions(scene_set):
    sample = scene_set.samples()
    ego = sample.states[:, 0]
    np.testing.assert_allclose(ego[:, :2], 0.0, atol=1e-5)  # origin at the ego
    np.testing.assert_allclose(sample.history[:, -1, 0, 5], 0.0, atol=1e-5)  # x-axis along its heading
    dist = np.linalg.norm(sample.states[..., :2], axis=-1)
    d = np.where(sample.present, dist, np.inf)
    assert np.all(np.diff(d[:, 1:], axis=1) >= -1e-5)  # slots by increasing distance
    ped = sample.history[:, -1, :, 0] == 1
    np.testing.assert_allclose(sample.radii[ped & sample.present], 0.5)
    np.testing.assert_allclose(sample.radii[~ped & sample.present], 0.9)
    # Desired speed is the scene maximum over its history; u_des follows the named policy.
    speeds = np.where(sample.history_mask, np.linalg.norm(sample.history[..., 3:5], axis=-1), 0).max(axis=(1, 2))
    np.testing.assert_allclose(sample.desired.desired_speed[:, 0], speeds, rtol=1e-5)
    u_des = desired_control("linear_feedback", sample.states, sample.desired, 0.5)
    np.testing.assert_allclose(np.where(sample.present[..., None], u_des, 0), sample.u_des, atol=1e-5)
    assert scene_set.metadata["desired"] == {"policy": "linear_feedback", "gain": 0.5, "desired_speed": "scene_max"}


def test_split_is_reproducible_and_has_no_overlap(rollout_dir, scene_set):
    frames = scene_set.scene_frame()
    def used(split):
        t = frames[scene_set.indices(split)]
        return set(np.concatenate([np.arange(f - SMALL.history + 1, f + SMALL.horizon + 1) for f in t]).tolist())
    train, test = used("train"), used("test")
    assert train and test and not (train & test)
    info = scene_set.metadata["split"]
    assert info["n_blocks"] == 3 and len(info["test_blocks"]) == 1
    assert info["n_train"] + info["n_test"] == scene_set.n_scenes
    skipped = scene_set.metadata["skipped_scenes"]
    assert scene_set.metadata["rows_used"] == scene_set.n_scenes + info["split_boundary"] + skipped["non_vehicle_ego"]
    table, summary = read_scenario(rollout_dir[0], "cross")
    again = build_scene_set(table, summary, SMALL, SMALL_SPLIT)
    np.testing.assert_array_equal(again.split, scene_set.split)
    np.testing.assert_array_equal(again.scene_rows, scene_set.scene_rows)
    others = [build_scene_set(table, summary, SMALL, SplitConfig(block_frames=20, seed=s)).metadata["split"]
              for s in range(4, 8)]
    assert any(o["test_blocks"] != info["test_blocks"] for o in others)
    with pytest.raises(ValueError, match="block_frames"):
        build_scene_set(table, summary, SMALL, SplitConfig(block_frames=10))


def test_cache_round_trip(tmp_path, scene_set):
    path = save_scene_set(scene_set, tmp_path / "c.npz")
    assert [p.name for p in tmp_path.iterdir()] == ["c.npz"]  # no temp file left behind
    loaded = load_scene_set(path)
    meta = read_metadata(path)
    assert meta["format_version"] == CACHE_FORMAT_VERSION and meta["config"]["n_max"] == 4
    assert meta["desired"]["policy"] == "linear_feedback"
    a, b = scene_set.samples("test"), loaded.samples("test")
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    np.savez(tmp_path / "other.npz", x=np.zeros(2))
    with pytest.raises(ValueError, match="not a resp scene cache"):
        load_scene_set(tmp_path / "other.npz")


def test_online_features_match_offline_numpy():
    """The jitted JAX path (what a policy runs online) equals the NumPy path (what built the dataset)."""
    rng = np.random.default_rng(0)
    states = rng.normal(size=(3, 6, 4, 4)) * np.array([10, 10, 3, 3])
    heading = rng.uniform(-np.pi, np.pi, size=(3, 6, 4))
    mask = rng.uniform(size=(3, 6, 4)) > 0.2
    mask[:, -1, 0] = True
    kinds, radii = np.array([[0, 0, 1, 0]] * 3), np.full((3, 4), 0.9)
    kw = dict(desired=DesiredPolicy("constant_turn_rate"), recent_window=3, horizon=5)
    ref = observe_scene(states, heading, mask, kinds, radii, **kw)
    online = jax.jit(lambda *a: observe_scene(*a, **kw))(*(jax.numpy.asarray(v) for v in (states, heading, mask, kinds, radii)))
    for x, y in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(online)):
        np.testing.assert_allclose(np.asarray(x, float), np.asarray(y, float), atol=1e-4)
    assert isinstance(online.history, jax.Array) and isinstance(ref.history, np.ndarray)


def test_nearest_slots_orders_by_distance_and_pads():
    pos = np.array([[0.0, 0.0], [5.0, 0.0], [1.0, 1.0], [-2.0, 0.0]])
    present = np.array([True, True, True, False])
    np.testing.assert_array_equal(nearest_slots(pos, present, 0, 3), [0, 2, 1])
    expect = [[1, 2, 0, -1, -1], [2, 0, 1, -1, -1]]
    np.testing.assert_array_equal(nearest_slots(pos, present, np.array([1, 2]), 5), expect)
    online = jax.jit(nearest_slots, static_argnums=3)(jax.numpy.asarray(pos), jax.numpy.asarray(present),
                                                      jax.numpy.array([1, 2]), 5)
    np.testing.assert_array_equal(online, expect)


def test_agent_type_policies(rollout_dir):
    """Default: vehicles are egos, the pedestrian (P4) stays as a neighbour; vehicles_only drops it; all keeps
    it as an ego too."""
    table, summary = read_scenario(rollout_dir[0], "cross")
    sets = {mode: build_scene_set(table, summary, SceneConfig(n_max=4, history=6, horizon=5, agent_types=mode),
                                  SMALL_SPLIT) for mode in ("vehicle_egos", "vehicles_only", "all")}
    ped_rows = {mode: s.table.row_agent_type == 1 for mode, s in sets.items()}
    ego_is_ped = {mode: ped_rows[mode][s.scene_rows[:, 0]] for mode, s in sets.items()}
    assert not ego_is_ped["vehicle_egos"].any() and ego_is_ped["all"].any()
    neighbour_rows = sets["vehicle_egos"].scene_rows[:, 1:]
    assert ped_rows["vehicle_egos"][neighbour_rows[neighbour_rows >= 0]].any()
    assert not ped_rows["vehicles_only"].any()
    assert sets["vehicles_only"].metadata["skipped_rows"]["agent_type_excluded"] == int(ped_rows["all"].sum())
    assert sets["vehicle_egos"].n_scenes + int(ego_is_ped["all"].sum()) == sets["all"].n_scenes
    with pytest.raises(ValueError, match="agent_types"):
        SceneConfig(agent_types="cars")
