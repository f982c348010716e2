"""Fixed-shape batches of SceneSample arrays: shapes, padding masks, drop_last, reproducible shuffling."""

import equinox as eqx
import jax
import numpy as np
import pytest

from resp_env.features import observe_scene
from training.data.batching import SceneBatches, take
from resp_env.desired import DesiredPolicy


def samples(n=10, t=4, agents=3, horizon=5):
    rng = np.random.default_rng(1)
    states = rng.normal(size=(n, t, agents, 4))
    mask = np.ones((n, t, agents), bool)
    mask[:, :, -1] = rng.uniform(size=(n, t)) > 0.5
    mask[:, -1, 0] = True
    sample = observe_scene(states, rng.normal(size=(n, t, agents)), mask, np.zeros((n, agents), int),
                           np.full((n, agents), 0.9), desired=DesiredPolicy("constant_velocity"), horizon=horizon)
    # Tag each scene with its index (in gamma_true) to track it through batching.
    tag = np.repeat(np.arange(n, dtype=np.float32)[:, None], agents, 1)
    return eqx.tree_at(lambda s: s.gamma_true, sample, tag)


def test_batches_have_fixed_shapes_and_pad_the_last_one():
    data = samples()
    batches = SceneBatches(data, 4, seed=0)
    out = list(batches)
    assert len(batches) == len(out) == 3
    for batch in out:
        assert batch.sample.history.shape == (4, 4, 3, 6) and batch.sample.future.shape == (4, 5, 3, 2)
        assert batch.sample.desired.recent_accel.shape == (4, 3, 2) and batch.valid.shape == (4,)
        assert isinstance(batch.sample.states, jax.Array)
    assert out[-1].valid.tolist() == [True, True, False, False]
    padded = jax.tree_util.tree_map(lambda a: np.asarray(a)[2:], out[-1].sample)
    assert not padded.present.any() and not padded.history_mask.any() and not np.abs(padded.history).any()
    seen = np.concatenate([np.asarray(b.sample.gamma_true[:, 0])[np.asarray(b.valid)] for b in out])
    np.testing.assert_array_equal(np.sort(seen), np.arange(10))  # every scene exactly once per epoch


def test_shuffle_is_seeded_per_epoch_and_drop_last():
    data = samples()
    first = SceneBatches(data, 3, seed=5, drop_last=True)
    assert len(first) == 3
    e0 = [np.asarray(b.sample.gamma_true[:, 0]) for b in first]
    e1 = [np.asarray(b.sample.gamma_true[:, 0]) for b in first]
    assert all(b.shape == (3,) for b in e0) and all(np.asarray(b.valid).all() for b in first.epoch(0))
    again = [np.asarray(b.sample.gamma_true[:, 0]) for b in SceneBatches(data, 3, seed=5, drop_last=True).epoch(0)]
    np.testing.assert_array_equal(np.concatenate(e0), np.concatenate(again))
    assert not np.array_equal(np.concatenate(e0), np.concatenate(e1))
    ordered = [np.asarray(b.sample.gamma_true[:, 0]) for b in SceneBatches(data, 5, shuffle=False)]
    np.testing.assert_array_equal(np.concatenate(ordered), np.arange(10))
    np.testing.assert_array_equal(take(data, np.array([2, 0])).gamma_true[:, 0], [2, 0])


def test_bad_batch_settings_are_refused():
    data = samples(n=2)
    with pytest.raises(ValueError, match="batch_size"):
        SceneBatches(data, 0)
    with pytest.raises(ValueError, match="drop_last"):
        SceneBatches(data, 4, drop_last=True)
