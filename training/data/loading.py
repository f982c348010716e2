"""Scenes of a cache split as a run sees them: the cache's settings (``cache_settings``), ``u_des`` recomputed for
another desired policy (``with_desired``), and the ``free_flow`` profile fitted on the cache's train split
(``free_flow_profile``). Shared by evaluation, the oracle, the yield test, the plots and the CLI."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from agents.desired_model import is_learned, learned_u_des, load_desired
from resp_env.desired import desired_control
from resp_env.free_flow import FreeFlowProfile
from resp_env.sample import SceneSample
from training.data.cache import load_scene_set
from training.data.free_flow import fit_free_flow, with_free_flow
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


def with_desired(samples: SceneSample, desired: str, gain: float, cache=None) -> SceneSample:
    """The same samples with ``u_des`` recomputed for the desired policy ``desired`` (NumPy arrays); ``learned:RUN``
    applies that ego-only model to each agent's own history (``training.train_desired``); ``free_flow`` looks up
    each agent's free-flow speed in the profile fitted on ``cache``'s train split (``free_flow_profile``; a path or
    a ``SceneSet``)."""
    if desired == "free_flow":
        if cache is None:
            raise ValueError("the free_flow desired policy needs the cache its speed profile is fitted on")
        return with_free_flow(samples, free_flow_profile(cache))
    if is_learned(desired):
        u_des = np.asarray(learned_u_des(load_desired(desired), samples))
    else:
        context = jax.tree_util.tree_map(jnp.asarray, samples.desired)
        u_des = np.asarray(desired_control(desired, jnp.asarray(samples.states), context, gain))
    u_des = np.where(np.asarray(samples.present)[..., None], u_des, 0.0).astype(samples.u_des.dtype)
    return dataclasses.replace(samples, u_des=u_des)


def load_split(
    cache: str | Path, split: str, desired: str | None = None, max_scenes: int = 0, seed: int = 0
) -> tuple[SceneSample, dict]:
    """Scenes of ``split`` (``"train"``/``"test"``) from a cache, optionally a random subset of ``max_scenes``,
    with ``u_des`` for ``desired`` (default: the cache's). Returns ``(samples, settings)``."""
    cache = Path(cache)
    if not cache.exists():
        raise FileNotFoundError(f"scene cache {cache} not found (build one with `resp data interaction`)")
    scene_set = load_scene_set(cache)
    settings = cache_settings(scene_set.metadata)
    indices = scene_set.indices(split)
    if indices.size == 0:
        raise ValueError(f"{cache} has no {split} scenes")
    if max_scenes and indices.size > max_scenes:
        indices = np.sort(np.random.default_rng(seed).choice(indices, max_scenes, replace=False))
    samples = scene_set.samples(indices=indices)
    if (desired or settings["desired"]) == "free_flow":  # per-agent free-flow speeds, fitted on the train split
        profile = free_flow_profile(cache, scene_set)
        if settings["desired"] != "free_flow":  # a cache built with --desired free_flow has them already
            samples = with_free_flow(samples, profile)
        settings = dict(settings, desired="free_flow", desired_gain=profile.gain, desired_speed="free_flow_profile",
                        free_flow=dict(profile.fit, lookahead_s=profile.lookahead_s, gain=profile.gain,
                                       global_speed=profile.global_speed, lat_accel_max=profile.lat_accel_max))
    elif desired is not None and desired != settings["desired"]:
        samples = with_desired(samples, desired, settings["desired_gain"], cache)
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
