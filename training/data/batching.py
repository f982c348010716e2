"""Fixed-shape JAX batches of ``SceneSample`` arrays, shared by the MLP and transformer CVAEs.

Every batch has exactly ``batch_size`` scenes, so a jitted train step compiles once. The last, partial batch of
an epoch is padded with empty scenes (all masks False, all arrays zero) and ``valid (B,)`` marks the real ones;
``drop_last=True`` drops it instead. Shuffling draws a permutation from ``numpy.random.default_rng([seed, epoch])``,
so epoch ``e`` has the same order in every run with the same seed.
"""

from __future__ import annotations

from typing import Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool

from resp_env.sample import SceneSample


class Batch(NamedTuple):
    """``sample``: a ``SceneSample`` with leading axis ``B`` (JAX arrays); ``valid (B,)``: real (not padding)."""

    sample: SceneSample
    valid: Bool[Array, "B"]


def num_scenes(samples: SceneSample) -> int:
    return int(samples.states.shape[0])


def take(samples: SceneSample, indices: np.ndarray) -> SceneSample:
    """Scenes ``indices`` of a batched ``SceneSample`` (NumPy or JAX leaves)."""
    return jax.tree_util.tree_map(lambda a: a[indices], samples)


def pad_scenes(samples: SceneSample, size: int) -> SceneSample:
    """Append empty scenes (zeros / False) up to ``size`` scenes."""
    missing = size - num_scenes(samples)
    if missing < 0:
        raise ValueError(f"cannot pad {num_scenes(samples)} scenes down to {size}")
    return jax.tree_util.tree_map(
        lambda a: np.concatenate([np.asarray(a), np.zeros((missing,) + a.shape[1:], a.dtype)]), samples
    )


class SceneBatches:
    """Iterate over ``samples`` (a ``SceneSample`` of NumPy arrays with a leading scene axis) in batches.

    ``iter(batches)`` runs the next epoch (0, 1, ...); ``batches.epoch(e)`` runs epoch ``e``. ``len(batches)`` is
    the number of batches per epoch.
    """

    def __init__(self, samples: SceneSample, batch_size: int, *, shuffle: bool = True, seed: int = 0,
                 drop_last: bool = False) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        n = num_scenes(samples)
        if n == 0:
            raise ValueError("no scenes to batch")
        if drop_last and n < batch_size:
            raise ValueError(f"drop_last with {n} scenes < batch_size {batch_size} gives no batch")
        self.samples = jax.tree_util.tree_map(np.asarray, samples)
        self.batch_size = batch_size
        self.shuffle = shuffle
        self.seed = seed
        self.drop_last = drop_last
        self._next_epoch = 0

    def __len__(self) -> int:
        n = num_scenes(self.samples)
        return n // self.batch_size if self.drop_last else -(-n // self.batch_size)

    def order(self, epoch: int) -> np.ndarray:
        n = num_scenes(self.samples)
        if not self.shuffle:
            return np.arange(n)
        return np.random.default_rng([self.seed, epoch]).permutation(n)

    def epoch(self, epoch: int) -> Iterator[Batch]:
        order = self.order(epoch)
        for b in range(len(self)):
            idx = order[b * self.batch_size:(b + 1) * self.batch_size]
            sample = take(self.samples, idx)
            valid = np.ones(self.batch_size, bool)
            if len(idx) < self.batch_size:
                valid[len(idx):] = False
                sample = pad_scenes(sample, self.batch_size)
            yield Batch(sample=jax.tree_util.tree_map(jnp.asarray, sample), valid=jnp.asarray(valid))

    def __iter__(self) -> Iterator[Batch]:
        epoch = self._next_epoch
        self._next_epoch += 1
        return self.epoch(epoch)
