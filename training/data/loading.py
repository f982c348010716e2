"""Scenes of a cache split as a run sees them: the cache's settings (``cache_settings``), its desired policy as
an object (``cache_desired``), ``u_des`` recomputed for another desired policy (``with_desired``), and the
``free_flow`` profile fitted on the cache's train split (``free_flow_profile``). Shared by evaluation, the oracle,
the yield test, the plots and the CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agents.desired_model import desired_policy
from resp_env.desired import ROAD_PROFILE, DesiredPolicy
from resp_env.free_flow import FreeFlowProfile
from resp_env.sample import SceneSample
from training.data.cache import load_scene_set, read_metadata
from training.data.desired import with_desired
from training.data.free_flow import fit_free_flow
from training.data.scenes import DT as SCENE_DT
from training.data.scenes import SceneSet


def cache_settings(metadata: dict) -> dict:
    """Desired policy, gain, recent-window and desired-speed mode the cache was built with."""
    config = metadata.get("config", {})
    return {
        "desired": config.get("desired_policy", "linear_feedback"),
        "desired_gain": float(config.get("desired_gain", 0.5)),
        "recent_window": int(config.get("recent_window", 3)),
        "desired_speed": config.get("desired_speed"),
        "dt": SCENE_DT,  # caches hold 10 Hz INTERACTION frames
    }


def cache_desired(cache, spec: str | None = None, scene_set: SceneSet | None = None) -> DesiredPolicy:
    """The ``DesiredPolicy`` named ``spec`` (default: the one the cache was built with) on a cache (a path or a
    loaded ``SceneSet``; ``scene_set``: the path's, when already loaded): ``free_flow`` with the profile fitted on
    its train split (``free_flow_profile``) and that fit's gain, ``learned:RUN`` that run's model, any other
    policy with the cache's gain."""
    loaded = cache if isinstance(cache, SceneSet) else scene_set
    settings = cache_settings(loaded.metadata if loaded is not None else read_metadata(cache))
    spec = spec or settings["desired"]
    if spec in ROAD_PROFILE:  # the road of the cache's train split, and the gain fitted on it
        profile = free_flow_profile(cache, scene_set)
        return desired_policy(spec, profile.gain, profile)
    return desired_policy(spec, settings["desired_gain"])


def load_split(
    cache: str | Path, split: str, desired: str | None = None, max_scenes: int = 0, seed: int = 0
) -> tuple[SceneSample, dict]:
    """Scenes of ``split`` (``"train"``, ``"test"``, or ``"all"``: the whole cache, for a model trained on another
    recording) from a cache, optionally a random subset of ``max_scenes``, with ``u_des`` for ``desired`` (default:
    the cache's). Returns ``(samples, settings)``."""
    cache = Path(cache)
    if not cache.exists():
        raise FileNotFoundError(f"scene cache {cache} not found (build one with `resp data interaction`)")
    scene_set = load_scene_set(cache)
    settings = cache_settings(scene_set.metadata)
    indices = scene_set.indices(None if split == "all" else split)
    if indices.size == 0:
        raise ValueError(f"{cache} has no {split} scenes")
    if max_scenes and indices.size > max_scenes:
        indices = np.sort(np.random.default_rng(seed).choice(indices, max_scenes, replace=False))
    samples = scene_set.samples(indices=indices)
    policy = cache_desired(cache, desired, scene_set)
    if policy != scene_set.desired:
        samples = with_desired(samples, policy)
    settings = dict(settings, desired=policy.spec, desired_gain=policy.gain)
    if policy.profile is not None:  # per-agent free-flow speeds, fitted on the train split
        road = policy.profile
        settings = dict(settings, desired_speed="free_flow_profile",
                        free_flow=dict(road.fit, lookahead_s=road.lookahead_s, gain=road.gain,
                                       global_speed=road.global_speed, lat_accel_max=road.lat_accel_max))
    settings = dict(settings, split=split, n_scenes=int(indices.size), scene_indices_seed=seed)
    return samples, settings


_PROFILES: dict = {}


def free_flow_profile(cache, scene_set=None):
    """The ``free_flow`` profile of a cache (a path, or a loaded ``SceneSet``), fitted on its TRAIN split
    (``training.data.free_flow``; cached per file), so train and test scenes of one cache see the same road."""
    if isinstance(cache, SceneSet):
        stored = cache.metadata.get("free_flow_profile")
        return FreeFlowProfile.from_json(stored) if stored else fit_free_flow(cache)
    key = str(Path(cache).resolve())
    if key not in _PROFILES:
        scene_set = scene_set if scene_set is not None else load_scene_set(cache)
        stored = scene_set.metadata.get("free_flow_profile")  # a cache built with --desired free_flow
        _PROFILES[key] = FreeFlowProfile.from_json(stored) if stored else fit_free_flow(scene_set)
    return _PROFILES[key]
