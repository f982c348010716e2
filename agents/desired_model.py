"""A learned free-motion desired policy: what each agent would do ALONE (the ``learned`` desired policy).

Ego-only: the input of agent i is its own history only (no neighbours), expressed in its own frame at the
conditioning time T (origin at its position, x along its heading): per step ``[x, y, vx, vy, cos dpsi, sin
dpsi, observed]`` of the last ``history_steps`` steps. The output is a correction to constant acceleration in
that frame, ``u_i = a_recent_i + MLP(features_i)`` (the last layer starts at zero, so an untrained model *is*
constant acceleration), rotated back to the scene's frame. Because it never sees the other agents, ``u_des`` says
what the agent would do in free motion and the responsibility filter has to explain the interaction.

Shapes (one scene, T history steps, N slots): ``history (T, N, 6)`` rows ``[type, x, y, vx, vy, psi]`` and
``history_mask (T, N)`` as in ``resp_env.sample.SceneSample`` (any common frame), ``recent_accel (N, 2)`` in
that frame -> ``u_des (N, 2)`` in that frame.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from agents.checkpoint import load_run_model
from agents.config import DictConfig
from resp_env.desired import LEARNED, ROAD_PROFILE, DesiredPolicy
from resp_env.dynamics import DEFAULT_DT
from resp_env.dynamics import step as dynamics_step
from resp_env.features import recent_acceleration, rotate, step_heading, wrap_angle
from resp_env.sample import SceneSample
from resp_env.free_flow import FreeFlowProfile

STEP_FEATURES = 7


@dataclasses.dataclass(frozen=True)
class DesiredModelConfig(DictConfig):
    """Architecture and training settings of the ego-only desired model (recorded with every run).

    ``rollout_horizon``: steps of the free-motion rollout the loss averages the displacement over;
    ``position_scale`` / ``velocity_scale``: feature scales (m, m/s).
    """

    history_steps: int = 10
    hidden: int = 128
    depth: int = 2
    position_scale: float = 10.0
    velocity_scale: float = 10.0
    rollout_horizon: int = 30
    batch_size: int = 64
    learning_rate: float = 1e-3
    max_steps: int = 800
    seed: int = 0
    recent_window: int = 3


class DesiredModel(eqx.Module):
    """``u_des = a_recent + MLP(own history)`` per agent (module docstring)."""

    layers: tuple[eqx.nn.Linear, ...]
    config: DesiredModelConfig = eqx.field(static=True)

    KIND: ClassVar[str] = "desired_mlp"

    def __init__(self, config: DesiredModelConfig, key: PRNGKeyArray):
        sizes = [config.history_steps * STEP_FEATURES] + [config.hidden] * config.depth + [2]
        keys = jax.random.split(key, len(sizes) - 1)
        layers = [eqx.nn.Linear(a, b, key=k) for a, b, k in zip(sizes[:-1], sizes[1:], keys)]
        last = layers[-1]
        layers[-1] = eqx.tree_at(lambda m: (m.weight, m.bias), last, (jnp.zeros_like(last.weight), jnp.zeros_like(last.bias)))
        self.layers = tuple(layers)
        self.config = config

    @classmethod
    def from_config(cls, values: dict[str, Any], key: PRNGKeyArray) -> "DesiredModel":
        return cls(DesiredModelConfig.from_dict(values), key)

    def features(self, history: Float[Array, "T N 6"], mask: Bool[Array, "T N"]) -> Float[Array, "N F"]:
        """Each agent's last ``history_steps`` steps in its own frame at the last step, flattened."""
        c = self.config
        hist, mask = history[-c.history_steps:], mask[-c.history_steps:]
        if hist.shape[0] != c.history_steps:
            raise ValueError(f"history has {hist.shape[0]} steps; the desired model needs {c.history_steps}")
        origin, yaw = hist[-1, :, 1:3], hist[-1, :, 5]
        pos = rotate(hist[..., 1:3] - origin[None], -yaw[None, :]) / c.position_scale
        vel = rotate(hist[..., 3:5], -yaw[None, :]) / c.velocity_scale
        dpsi = wrap_angle(hist[..., 5] - yaw[None])
        feats = jnp.concatenate([pos, vel, jnp.cos(dpsi)[..., None], jnp.sin(dpsi)[..., None],
                                 mask[..., None].astype(pos.dtype)], axis=-1)
        feats = jnp.where(mask[..., None], feats, 0.0)  # (T, N, F)
        return jnp.moveaxis(feats, 0, 1).reshape(feats.shape[1], -1)

    @property
    def history_steps(self) -> int:
        """Steps of the agent's own history the model reads (``resp_env.desired.DesiredPolicy.history_steps``)."""
        return self.config.history_steps

    @property
    def recent_window(self) -> int:
        """Steps over which the recent acceleration it corrects is measured."""
        return self.config.recent_window

    def correction(self, feats: Float[Array, "N F"]) -> Float[Array, "N 2"]:
        x = feats
        for layer in self.layers[:-1]:
            x = jax.nn.gelu(jax.vmap(layer)(x))
        return jax.vmap(self.layers[-1])(x)

    def __call__(
        self, history: Float[Array, "T N 6"], mask: Bool[Array, "T N"], recent_accel: Float[Array, "N 2"]
    ) -> Float[Array, "N 2"]:
        """``u_des (N, 2)`` in the frame of ``history``; zero for agents not observed at the last step."""
        yaw = history[-1, :, 5]
        local = rotate(recent_accel, -yaw) + self.correction(self.features(history, mask))
        u = rotate(local, yaw)
        return jnp.where(mask[-1][:, None], u, 0.0).astype(history.dtype)

    def free_rollout(
        self, history: Float[Array, "T N 6"], mask: Bool[Array, "T N"], horizon: int, dt: float = DEFAULT_DT
    ) -> Float[Array, "H N 2"]:
        """Every agent alone, following this policy for ``horizon`` steps (double integrator, heading along the
        velocity as in ``training.transformer.rollout``): positions ``(H, N, 2)`` in the frame of ``history``. Agents not
        observed at the last step stay where they are. Differentiable (the training loss)."""
        present = mask[-1]
        window = self.config.recent_window

        def body(carry, _):
            hist, m = carry
            accel = recent_acceleration(hist[..., 3:5], m, window, dt)
            u = self(hist, m, accel)
            state = dynamics_step(hist[-1, :, 1:5], u, dt)
            psi = step_heading(state[:, 2:], hist[-1, :, 5])
            row = jnp.concatenate([hist[-1, :, :1], state, psi[:, None]], -1)
            row = jnp.where(present[:, None], row, hist[-1])
            hist = jnp.concatenate([hist[1:], row[None]], 0)
            m = jnp.concatenate([m[1:], present[None]], 0)
            return (hist, m), row[:, 1:3]

        hist = history[-max(self.config.history_steps, window + 1):]
        _, positions = jax.lax.scan(body, (hist, mask[-hist.shape[0]:]), None, length=horizon)
        return positions


# ----- the learned desired policy, ``learned:RUN`` (the model of a `resp train desired` run) -------------------
LEARNED_PREFIX = "learned:"


def is_learned(desired: str) -> bool:
    """Whether a desired-policy name is ``learned:RUN``."""
    return desired.startswith(LEARNED_PREFIX)


_LOADED: dict[str, DesiredModel] = {}


def load_desired(desired: str) -> DesiredModel:
    """The model of ``learned:RUN`` (cached per run folder)."""
    run = desired[len(LEARNED_PREFIX):]
    if run not in _LOADED:
        _LOADED[run] = load_run_model(run, DesiredModel, "`resp train desired`")
    return _LOADED[run]


def desired_policy(spec: str, gain: float = 0.5, profile=None) -> DesiredPolicy:
    """The ``DesiredPolicy`` a spec names: a ``resp_env.desired`` policy (with its ``gain`` and, for ``free_flow``,
    ``lane_following``, its road ``profile``) or ``learned:RUN`` (that run's model, loaded once per run folder)."""
    if is_learned(spec):
        return DesiredPolicy(LEARNED, gain, learned=load_desired(spec), source=spec)
    return DesiredPolicy(spec, gain, profile=profile if spec in ROAD_PROFILE else None)


def desired_policy_from_dict(values: dict) -> DesiredPolicy:
    """The inverse of ``DesiredPolicy.to_dict`` (the record a run or dataset stores)."""
    profile = values.get("profile")
    return desired_policy(values["policy"], float(values.get("gain", 0.5)),
                          None if profile is None else FreeFlowProfile.from_json(profile))


def desired_u_of_samples(policy: DesiredPolicy, samples: SceneSample, chunk: int = 4096) -> np.ndarray:
    """``u_des (S, N, 2)`` of a batched host ``SceneSample`` (each scene's frame) under ``policy``, from each
    sample's stored desired context (and, for a learned policy, each agent's own history); 0 for absent slots."""
    def one(sample):
        u = policy(sample.states, sample.desired, sample.history, sample.history_mask)
        return jnp.where(sample.present[:, None], u, 0.0)

    run = jax.jit(jax.vmap(one))
    n = int(samples.present.shape[0])
    parts = [np.asarray(run(jax.tree_util.tree_map(lambda x: jnp.asarray(x[i:i + chunk]), samples)))
             for i in range(0, n, chunk)]
    return np.concatenate(parts, 0).astype(np.asarray(samples.u_des).dtype)
