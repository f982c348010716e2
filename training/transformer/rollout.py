"""Autoregressive multi-agent rollouts from a ``SceneSample`` (the paper's evaluation protocol, Sec. V-B).

Each step: rebuild the ``SceneSample`` of the current history window with ``resp_env.features.observe_scene``
(re-centred on the ego, desired context and ``u_des`` recomputed causally from the rolled-out history, exactly as
the data pipeline builds recorded samples), ask a policy for controls in that ego frame (the CVAE: z from the
prior -> gamma -> filter -> u), rotate them back, integrate with ``resp_env.dynamics.step``, shift the history
window by one step, repeat. The loop is a ``lax.scan``; K independent rollouts per scene (z redrawn every step) and
scenes are vmapped, and the whole thing is jitted per chunk of scenes.

Frame: the initial sample's ego frame (its positions are what ``SceneSample.future`` holds). Agents present at T
are rolled out for the whole horizon; agents absent at T stay absent. Headings of the rebuilt history follow the
velocity (held when slower than ``resp_env.features.HEADING_MIN_SPEED``), as for simulated double integrators.

A policy is ``policy(sample, key) -> (u (N, 2), gamma (N,))`` for ONE scene in its ego frame.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from training.progress import first_compiles

from agents.model import ResponsibilityModel
from resp_env.dynamics import DEFAULT_DT, step as dynamics_step
from resp_env.desired import FREE_FLOW_MAX_YAW_RATE, DesiredPolicy
from resp_env.features import observe_scene, recent_yaw_rate, rotate, step_heading
from resp_env.filter import unconstrained_optimum
from resp_env.sample import SceneSample

Policy = Callable[[SceneSample, jax.Array], tuple[jax.Array, jax.Array]]


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """How rebuilt samples are made: the dataset's (or model's) desired policy, whole (a ``DesiredPolicy``: a
    ``free_flow`` one's road profile is looked up at every step's world position, a learned one reads the rebuilt
    history), and the recent-window and step of the data."""

    desired: DesiredPolicy = DesiredPolicy()
    recent_window: int = 3
    dt: float = DEFAULT_DT

    def to_dict(self) -> dict:
        return {"desired": self.desired.describe(), "recent_window": self.recent_window, "dt": self.dt}


class RolloutResult(eqx.Module):
    """``positions (H, N, 2)`` in the initial ego frame, ``gamma (H, N)`` used at each step, ``u (H, N, 2)``."""

    positions: jax.Array
    gamma: jax.Array
    u: jax.Array


def model_policy(model: ResponsibilityModel) -> Policy:
    """One prior sample of the model per step: ``u_hat`` and ``gamma`` (zeros for direct-u)."""

    def policy(sample: SceneSample, key: jax.Array):
        prediction = model.sample(key, sample, 1)
        return prediction.u_hat[0], prediction.gamma[0]

    return policy


def model_no_filter_policy(model: ResponsibilityModel) -> Policy:
    """The ``responsibility_no_filter`` ablation: the model's gamma (one prior sample per step, as in
    ``model_policy``) with the filter removed: the filter's unconstrained optimum under the model's objective
    (``resp_env.filter.unconstrained_optimum``; ``gamma / (gamma + beta1) * u_des`` under the paper's), gamma
    floored at the filter's convexity floor."""
    params = model.filter_params

    def policy(sample: SceneSample, key: jax.Array):
        gamma = jnp.maximum(model.sample_gamma(key, sample), params.gamma_floor)
        u = unconstrained_optimum(sample.u_des, sample.states, gamma, params)
        return jnp.where(sample.present[:, None], u, 0.0), gamma

    return policy


def desired_policy(sample: SceneSample, key: jax.Array):
    """Follow ``u_des`` (recomputed each step by ``observe_scene``); gamma reported as zeros."""
    return sample.u_des, jnp.zeros(sample.present.shape, sample.u_des.dtype)


def rollout_scene(
    policy: Policy, sample: SceneSample, key: jax.Array, horizon: int, config: RolloutConfig, remat: bool = False
) -> RolloutResult:
    """Roll one scene forward ``horizon`` steps (jit-able, vmap-able, differentiable in the policy's parameters:
    the training rollout loss backpropagates through it). ``remat``: recompute each step in the backward pass
    (``jax.checkpoint``) instead of storing its activations, for long horizons under ``jax.grad``."""
    hist = sample.history
    states_w = hist[..., 1:5]
    heading_w = hist[..., 5]
    mask_w = sample.history_mask
    present = sample.present
    agent_type = hist[-1, :, 0]
    radii = sample.radii
    speed = jnp.where(present, sample.desired.desired_speed, 0.0)  # each agent's, held over the rollout

    desired = config.desired

    def road_speed(states_w, heading_w, mask_w):
        """Each agent's target speed at its current world position (the sample's frame -> world): the policy's
        road profile where it has one, else the speed held from the sample."""
        xy = rotate(states_w[-1, :, :2], sample.ego_yaw) + sample.ego_origin
        v = jnp.sqrt(jnp.sum(states_w[-1, :, 2:] ** 2, -1) + 1e-12)
        omega = jnp.clip(recent_yaw_rate(heading_w, mask_w, config.recent_window, config.dt),
                         -FREE_FLOW_MAX_YAW_RATE, FREE_FLOW_MAX_YAW_RATE)
        return jnp.where(present, desired.road_speed(xy, heading_w[-1] + sample.ego_yaw, v, omega, speed), 0.0)

    def body(carry, step_key):
        states_w, heading_w, mask_w = carry
        current = observe_scene(
            states_w, heading_w, mask_w, agent_type, radii, desired=desired,
            desired_speed=road_speed(states_w, heading_w, mask_w), recent_window=config.recent_window, dt=config.dt,
        )
        if desired.follows_path and sample.path is not None:
            # Pursue the sample's path: it and the carry are in the initial sample's frame, ``current`` is
            # re-centred on the ego (headings differ by its ``ego_yaw``).
            now = states_w[-1]
            heading = desired.path_heading(now[:, :2], jnp.sqrt(jnp.sum(now[:, 2:] ** 2, -1) + 1e-12), sample.path,
                                           sample.path_mask, current.desired.heading + current.ego_yaw)
            context = dataclasses.replace(current.desired, heading=heading - current.ego_yaw)
            u_des = jnp.where(present[:, None], desired(current.states, context), 0.0).astype(current.u_des.dtype)
            current = dataclasses.replace(current, desired=context, u_des=u_des)
        u_local, gamma = policy(current, step_key)
        u_world = rotate(jnp.where(present[:, None], u_local, 0.0), current.ego_yaw)
        new_state = dynamics_step(states_w[-1], u_world, config.dt)
        new_state = jnp.where(present[:, None], new_state, 0.0)
        new_heading = step_heading(new_state[:, 2:], heading_w[-1])  # finite gradients for slow/absent agents
        # The model may compute in another precision than the recorded history (e.g. x64 on): keep the carry's.
        states_w = jnp.concatenate([states_w[1:], new_state[None].astype(states_w.dtype)], axis=0)
        heading_w = jnp.concatenate([heading_w[1:], new_heading[None].astype(heading_w.dtype)], axis=0)
        mask_w = jnp.concatenate([mask_w[1:], present[None]], axis=0)
        return (states_w, heading_w, mask_w), (new_state[:, :2], gamma, u_world)

    if remat:
        body = jax.checkpoint(body)
    keys = jax.random.split(key, horizon)
    _, (positions, gammas, controls) = jax.lax.scan(body, (states_w, heading_w, mask_w), keys)
    return RolloutResult(positions=positions, gamma=gammas, u=controls)


def rollout_batch(
    policy: Policy,
    samples: SceneSample,
    key: jax.Array,
    horizon: int,
    n_samples: int,
    config: RolloutConfig,
    chunk: int = 64,
    progress: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """K = ``n_samples`` rollouts of every scene of a batched host ``SceneSample``.

    Returns NumPy ``positions (S, K, H, N, 2)`` and ``gamma (S, K, H, N)``. Scenes go in chunks of ``chunk``
    (the last chunk is padded by repetition so only one shape is compiled).
    """
    n = int(samples.present.shape[0])

    @eqx.filter_jit
    def run(chunk_samples, chunk_keys):
        def per_scene(sample, scene_key):
            ks = jax.random.split(scene_key, n_samples)
            return jax.vmap(lambda k: rollout_scene(policy, sample, k, horizon, config))(ks)

        return jax.vmap(per_scene)(chunk_samples, chunk_keys)

    scene_keys = jax.random.split(key, max(n, 1))
    size = min(chunk, n)
    positions, gammas = [], []
    for start in first_compiles(range(0, n, size), "rollout", progress):
        index = np.arange(start, start + size) % n
        part = jax.tree_util.tree_map(lambda x: jnp.asarray(x[index]), samples)
        out = run(part, scene_keys[index])
        valid = min(size, n - start)
        positions.append(np.asarray(out.positions)[:valid])
        gammas.append(np.asarray(out.gamma)[:valid])
    return np.concatenate(positions), np.concatenate(gammas)


def follow_desired(
    samples: SceneSample, horizon: int, config: RolloutConfig, chunk: int = 256
) -> np.ndarray:
    """The "following u_des" baseline for ``config.desired``: ``(S, 1, H, N, 2)``."""
    positions, _ = rollout_batch(desired_policy, samples, jax.random.PRNGKey(0), horizon, 1, config, chunk)
    return positions
