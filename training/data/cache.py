"""Scene cache: one ``.npz`` holding a ``SceneSet`` compactly (scenes as row indices into their tracks).

Entries (``S`` scenes, ``R`` rows, ``K`` tracks, ``F`` files):

- ``metadata``: a 0-d unicode array holding JSON: ``format`` (``"resp.interaction_scenes"``), ``format_version``,
  ``created`` (UTC, ISO 8601), ``config`` (``SceneConfig``), ``desired`` (policy, gain, desired speed),
  ``split`` (``SplitConfig``, test blocks, counts), ``read`` (source files with sha256, rows, gaps, agent types),
  ``skipped_rows`` / ``skipped_examples`` / ``skipped_scenes`` (reason -> count / first ``file:line``),
  ``rows_used``, ``scenes`` (counts);
- ``track_table.<field>``: the ``TrackTable`` columns (``(R,)`` rows, ``(K,)`` tracks, ``files (F,)``);
- ``control (R, 2)``, ``radius (R,)``, ``scene_rows (S, n_max)``, ``split (S,)``;
- from version 2, when the cache was built on a map (``metadata["map"]``, ``metadata["routes"]``): the
  ``training.data.routes.TrackRoutes`` arrays ``routes.<field>`` (``routes.path (K, W, 2)`` the driven route of each
  track, ``routes.matched (K,)``, ``routes.lateral (R,)``, ``routes.causal (R,)`` into
  ``routes.candidate_path (P, W, 2)``, ...). Version 1 caches (no routes) still load, with ``routes=None``.

Loading reads these arrays (no pickle) and materialises ``SceneSample`` arrays on demand
(``SceneSet.samples``), which takes about a second per 25k scenes. Written atomically (temp file, ``os.replace``).
"""

from __future__ import annotations

import datetime
import json
from pathlib import Path

from resp_env.atomic import atomic_open
from resp_env.file_format import FileFormatError, check_header, json_entry, read_npz, require_keys

import numpy as np

from training.data.interaction import TrackTable
from training.data.routes import TrackRoutes
from training.data.scenes import SceneConfig, SceneSet

CACHE_FORMAT = "resp.interaction_scenes"
CACHE_FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)  # 1: before routes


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
    if scene_set.routes is not None:
        arrays.update(scene_set.routes.to_arrays())
    with atomic_open(path, "wb") as handle:
        np.savez_compressed(handle, **arrays)
    return path


WHAT = "resp scene cache"
ARRAYS = ("control", "radius", "scene_rows", "split")


def read_metadata(path: str | Path) -> dict:
    """The cache's metadata JSON, without loading its arrays."""
    return _check_metadata(path, read_npz(path, WHAT, keys=("metadata",)))


def _check_metadata(path, arrays: dict) -> dict:
    require_keys(path, arrays, ("metadata",), WHAT)
    metadata = json_entry(path, arrays["metadata"], WHAT)
    found = metadata.get("format_version") if isinstance(metadata, dict) else None
    version = found if found in READABLE_VERSIONS else CACHE_FORMAT_VERSION  # an unknown version fails the check
    return check_header(path, metadata, CACHE_FORMAT, version, WHAT, "rebuild it with `resp data interaction`")


def load_scene_set(path: str | Path) -> SceneSet:
    """Load a cache written by ``save_scene_set``; a malformed file raises ``FileFormatError`` (one line)."""
    path = Path(path)
    arrays = read_npz(path, WHAT)
    metadata = _check_metadata(path, arrays)
    require_keys(path, arrays, ARRAYS, WHAT)
    has_routes = "routes" in metadata
    if has_routes:
        require_keys(path, arrays, TrackRoutes.names(), WHAT)
    try:
        config = SceneConfig(**metadata["config"])
        table = TrackTable.from_arrays(arrays)
        routes = TrackRoutes.from_arrays(arrays) if has_routes else None
        if routes is not None:
            routes.check_shapes(table)
    except (KeyError, TypeError, ValueError) as err:
        raise FileFormatError(f"{path}: inconsistent {WHAT} ({type(err).__name__}: {err})") from None
    return SceneSet(
        table=table,
        control=arrays["control"],
        radius=arrays["radius"],
        scene_rows=arrays["scene_rows"],
        split=arrays["split"],
        config=config,
        metadata=metadata,
        routes=routes,
    )
