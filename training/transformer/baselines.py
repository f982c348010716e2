"""Kinematic extrapolation baselines for trajectory evaluation (closed form, from the state at T).

- ``constant_velocity``: ``p + v t``.
- ``constant_acceleration``: ``p + v t + a t^2 / 2`` with ``a = desired.recent_accel`` (the causal recent
  acceleration the data pipeline stores, ``resp_env.features.recent_acceleration``).
- ``constant_turn_rate``: constant turn rate and speed (CTRV) with ``omega = desired.yaw_rate`` and heading along
  the velocity: an arc of radius ``speed / omega`` (the straight line where ``|omega| < 1e-4`` rad/s).

The "following u_des" baselines (each desired policy, u_des recomputed every step) are rollouts, see
``training.transformer.rollout.follow_desired``.

All functions take a batched ``SceneSample`` (leading axis S, NumPy arrays) and return predicted positions
``(S, 1, H, N, 2)`` in the sample's ego frame (one deterministic "sample"), for ``training.transformer.metrics``.
"""

from __future__ import annotations

import numpy as np

from resp_env.dynamics import DEFAULT_DT
from resp_env.sample import SceneSample

KINEMATIC_BASELINES = ("constant_velocity", "constant_acceleration", "constant_turn_rate")
STRAIGHT_YAW_RATE = 1e-4


def _times(horizon: int, dt: float) -> np.ndarray:
    return (np.arange(1, horizon + 1) * dt)[None, :, None, None]  # (1, H, 1, 1)


def constant_velocity(samples: SceneSample, horizon: int, dt: float = DEFAULT_DT) -> np.ndarray:
    s = np.asarray(samples.states, np.float64)[:, None]  # (S, 1, N, 4)
    pos = s[..., :2] + s[..., 2:] * _times(horizon, dt)
    return pos[:, None]


def constant_acceleration(samples: SceneSample, horizon: int, dt: float = DEFAULT_DT) -> np.ndarray:
    s = np.asarray(samples.states, np.float64)[:, None]
    a = np.asarray(samples.desired.recent_accel, np.float64)[:, None]
    t = _times(horizon, dt)
    pos = s[..., :2] + s[..., 2:] * t + 0.5 * a * t**2
    return pos[:, None]


def constant_turn_rate(samples: SceneSample, horizon: int, dt: float = DEFAULT_DT) -> np.ndarray:
    s = np.asarray(samples.states, np.float64)[:, None]
    omega = np.asarray(samples.desired.yaw_rate, np.float64)[:, None, :, None]  # (S, 1, N, 1)
    speed = np.linalg.norm(s[..., 2:], axis=-1, keepdims=True)
    heading = np.arctan2(s[..., 3:4], s[..., 2:3])
    t = _times(horizon, dt)
    turning = np.abs(omega) >= STRAIGHT_YAW_RATE
    safe_omega = np.where(turning, omega, 1.0)
    arc_x = speed / safe_omega * (np.sin(heading + omega * t) - np.sin(heading))
    arc_y = speed / safe_omega * (np.cos(heading) - np.cos(heading + omega * t))
    straight = s[..., 2:] * t
    disp = np.where(turning, np.concatenate([arc_x, arc_y], axis=-1), straight)
    return (s[..., :2] + disp)[:, None]


_BASELINES = {
    "constant_velocity": constant_velocity,
    "constant_acceleration": constant_acceleration,
    "constant_turn_rate": constant_turn_rate,
}


def kinematic_prediction(name: str, samples: SceneSample, horizon: int, dt: float = DEFAULT_DT) -> np.ndarray:
    """Dispatch a kinematic baseline by name: ``(S, 1, H, N, 2)``."""
    try:
        fn = _BASELINES[name]
    except KeyError:
        raise ValueError(f"unknown kinematic baseline {name!r}; choose one of {', '.join(KINEMATIC_BASELINES)}") from None
    present = np.asarray(samples.present, bool)[:, None, None, :, None]
    return np.where(present, fn(samples, horizon, dt), 0.0)
