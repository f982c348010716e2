"""Train/test split by contiguous time blocks, with no frame shared between the splits' windows.

Each recording's frames ``[first, last]`` are cut into ``n = max(1, n_frames // block_frames)`` contiguous blocks
(the remainder joins the last block). Over all blocks of all recordings, ``round(test_fraction * total)``
(at least 1, at most total - 1) are drawn as test blocks by ``numpy.random.default_rng(seed)``: reproducible.

A scene at frame T uses the frames of its window ``[T - history + 1, T + horizon]`` (history and ground-truth
future). It belongs to a split only if every block its window touches belongs to that split; scenes whose window
straddles a train/test boundary are excluded (counted as ``split_boundary``), so no test scene's history or
future overlaps any frame a training scene uses, and vice versa.
"""

from __future__ import annotations

import dataclasses

import numpy as np

TRAIN, TEST, EXCLUDED = 0, 1, -1
SPLIT_NAMES = {"train": TRAIN, "test": TEST}


@dataclasses.dataclass(frozen=True)
class SplitConfig:
    test_fraction: float = 0.2
    block_frames: int = 300  # 30 s at 10 Hz
    seed: int = 0


def split_scenes(
    scene_recording: np.ndarray,
    scene_frame: np.ndarray,
    recording_frames: dict[int, tuple[int, int]],
    history: int,
    horizon: int,
    config: SplitConfig = SplitConfig(),
) -> tuple[np.ndarray, dict]:
    """Label scenes ``TRAIN``/``TEST``/``EXCLUDED``.

    ``scene_recording (S,)``, ``scene_frame (S,)`` (frame T), ``recording_frames``: recording -> (first, last)
    frame. Returns ``labels (S,)`` int8 and a JSON-able description (config, blocks, test blocks with frame ranges).
    """
    if not 0.0 < config.test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in (0, 1), got {config.test_fraction}")
    if config.block_frames < 1:
        raise ValueError(f"block_frames must be positive, got {config.block_frames}")
    if config.block_frames < history + horizon:
        raise ValueError(
            f"block_frames ({config.block_frames}) must be at least history + horizon ({history + horizon}) frames, "
            "or no scene window fits inside a block"
        )
    recordings = sorted(recording_frames)
    n_blocks = {r: max(1, (recording_frames[r][1] - recording_frames[r][0] + 1) // config.block_frames) for r in recordings}
    all_blocks = [(r, b) for r in recordings for b in range(n_blocks[r])]
    total = len(all_blocks)
    if total < 2:
        raise ValueError(
            f"recordings too short to split: {total} block of {config.block_frames} frames; use a smaller block_frames"
        )
    n_test = int(min(max(1, round(config.test_fraction * total)), total - 1))
    rng = np.random.default_rng(config.seed)
    chosen = sorted(int(i) for i in rng.choice(total, size=n_test, replace=False))
    is_test = {r: np.zeros(n_blocks[r], bool) for r in recordings}
    for i in chosen:
        r, b = all_blocks[i]
        is_test[r][b] = True

    labels = np.full(scene_frame.shape, EXCLUDED, np.int8)
    for r in recordings:
        sel = scene_recording == r
        first, last = recording_frames[r]
        lo = np.clip(scene_frame[sel] - history + 1, first, last)
        hi = np.clip(scene_frame[sel] + horizon, first, last)
        block_lo = np.minimum((lo - first) // config.block_frames, n_blocks[r] - 1)
        block_hi = np.minimum((hi - first) // config.block_frames, n_blocks[r] - 1)
        prefix = np.concatenate([[0], np.cumsum(is_test[r])])
        n_test_touched = prefix[block_hi + 1] - prefix[block_lo]
        touched = block_hi - block_lo + 1
        labels[np.flatnonzero(sel)] = np.where(
            n_test_touched == 0, TRAIN, np.where(n_test_touched == touched, TEST, EXCLUDED)
        )

    def block_range(r: int, b: int) -> list[int]:
        first, last = recording_frames[r]
        start = first + b * config.block_frames
        stop = last if b == n_blocks[r] - 1 else start + config.block_frames - 1
        return [int(start), int(stop)]

    info = {
        **dataclasses.asdict(config),
        "n_blocks": total,
        "test_blocks": [{"recording": int(r), "block": int(b), "frames": block_range(r, b)}
                        for r, b in (all_blocks[i] for i in chosen)],
        "rule": "a scene belongs to a split only if its whole window [T-history+1, T+horizon] lies in that split's blocks",
    }
    return labels, info
