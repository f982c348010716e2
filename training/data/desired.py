"""Samples with ``u_des`` (and its context) recomputed for a desired policy: ``with_desired``.

What a ``resp_env.desired.DesiredPolicy`` needs beyond the stored context is looked up here, from the sample:
a path-following policy (``lane_following``) heads for a point ahead on each agent's path (``SceneSample.path``,
``resp_env.env_routes.lane_heading``); a policy with a road profile (``free_flow``, ``lane_following``) takes
each agent's target speed from the profile at its world position (``training.data.free_flow.free_flow_speeds``);
a learned one reads each agent's own history. Shared by the data pipeline, evaluation, the oracle and the CLI."""

from __future__ import annotations

import dataclasses

import numpy as np

from agents.desired_model import desired_u_of_samples
from resp_env.desired import DesiredPolicy
from resp_env.sample import SceneSample
from training.data.free_flow import free_flow_speeds


def with_desired(samples: SceneSample, desired: DesiredPolicy) -> SceneSample:
    """The same batched samples (NumPy arrays) with the desired context and ``u_des`` of ``desired`` (module
    docstring). A path-following policy needs the samples' paths (a cache built with a map)."""
    context = samples.desired
    if desired.follows_path:
        if samples.path is None:
            raise ValueError(f"the {desired.spec} desired policy follows each agent's path: build the cache with a "
                             f"map (resp data interaction --map)")
        states = np.asarray(samples.states)
        heading = desired.path_heading(states[..., :2], np.hypot(states[..., 2], states[..., 3]), np.asarray(samples.path),
                                       np.asarray(samples.path_mask), np.asarray(context.heading))
        context = dataclasses.replace(context, heading=np.asarray(heading, np.asarray(context.heading).dtype))
    if desired.profile is not None:
        context = dataclasses.replace(context, desired_speed=free_flow_speeds(desired.profile,
                                                                              dataclasses.replace(samples, desired=context)))
    samples = dataclasses.replace(samples, desired=context)
    return dataclasses.replace(samples, u_des=desired_u_of_samples(desired, samples))


def with_free_flow(samples: SceneSample, profile) -> SceneSample:
    """``with_desired`` for the ``free_flow`` policy of ``profile`` (a ``resp_env.free_flow.FreeFlowProfile``)."""
    return with_desired(samples, DesiredPolicy("free_flow", profile.gain, profile))
