"""Scene cache: one ``.npz`` holding a ``SceneSet`` compactly (scenes as row indices into their tracks).

Entries (``S`` scenes, ``R`` rows, ``K`` tracks, ``F`` files):

- ``metadata``: a 0-d unicode array holding JSON: ``format`` (``"resp.interaction_scenes"``), ``format_version``,
  ``created`` (UTC, ISO 8601), ``config`` (``SceneConfig``), ``desired`` (policy, gain, desired speed),
  ``split`` (``SplitConfig``, test blocks, counts), ``read`` (source files with sha256, rows, gaps, agent types),
  ``skipped_rows`` / ``skipped_examples`` / ``skipped_scenes`` (reason -> count / first ``file:line``),
  ``rows_used``, ``scenes`` (counts);
- ``track_table.<field>``: the ``TrackTable`` columns (``(R,)`` rows, ``(K,)`` tracks, ``files (F,)``);
- ``control (R, 2)``, ``radius (R,)``, ``scene_rows (S, n_max)``, ``split (S,)``.

Loading reads these arrays (no pickle) and materialises ``SceneSample`` arrays on demand
(``SceneSet.samples``), which takes about a second per 25k scenes. Written atomically (temp file, ``os.replace``).
"""

from __future__ import annotations

import datetime
import json
import os
from resp_env.atomic import atomic_open
from pathlib import Path

import numpy as np

from training.data.interaction import TrackTable
from training.data.scenes import SceneConfig, SceneSet

CACHE_FORMAT = "resp.interaction_scenes"
CACHE_FORMAT_VERSION = 1


def save_scene_set(scene_set: SceneSet, path: str | Path) -> Path:
    """Write ``scene_set`` to ``path`` (``.npz``) atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    metadata = {
        "format": CACHE_FORMAT,
        "format_version": CACHE_FORMAT_VERSION,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        **scene_set.metadata,
    }
    arrays = {
        "metadata": np.asarray(json.dumps(metadata)),
        **scene_set.table.to_arrays(),
        "control": scene_set.control,
        "radius": scene_set.radius,
        "scene_rows": scene_set.scene_rows,
        "split": scene_set.split,
    }
    with atomic_open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    return path


def read_metadata(path: str | Path) -> dict:
    """The cache's metadata JSON, without loading its arrays."""
    with np.load(Path(path), allow_pickle=False) as data:
        return _check_metadata(path, data)


def _check_metadata(path, data) -> dict:
    if "metadata" not in data.files:
        raise ValueError(f"{path}: not a resp scene cache (no metadata entry)")
    metadata = json.loads(str(data["metadata"]))
    if metadata.get("format") != CACHE_FORMAT:
        raise ValueError(f"{path}: not a resp scene cache (format {metadata.get('format')!r})")
    if metadata.get("format_version") != CACHE_FORMAT_VERSION:
        raise ValueError(
            f"{path}: cache format version {metadata.get('format_version')} but this resp reads "
            f"{CACHE_FORMAT_VERSION}; rebuild it with `resp data interaction`"
        )
    return metadata


def load_scene_set(path: str | Path) -> SceneSet:
    """Load a cache written by ``save_scene_set``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such cache file")
    with np.load(path, allow_pickle=False) as data:
        metadata = _check_metadata(path, data)
        arrays = {name: data[name] for name in data.files}
    config = SceneConfig(**metadata["config"])
    return SceneSet(
        table=TrackTable.from_arrays(arrays),
        control=arrays["control"],
        radius=arrays["radius"],
        scene_rows=arrays["scene_rows"],
        split=arrays["split"],
        config=config,
        metadata=metadata,
    )
