"""Trajectory metrics of predicted rollouts: ADE, miss rate, collision rate, with standard errors.

Definitions (the unit is one (scene, agent) with at least one observed future step within the horizon):

- **ADE**: mean over the observed steps of the horizon of the displacement ``|p_hat - p|`` (m).
- **Miss**: the *largest* displacement over the observed steps of the horizon exceeds ``threshold`` (1 m). This is
  the paper's definition (Sec. V-B, "maximum distance error ... exceeds 1 m"), NOT INTERPRET's, which rotates the
  error into the ground-truth heading and uses speed-dependent longitudinal thresholds.
- **Collision**: the agent's predicted disc overlaps another present agent's predicted disc
  (``|p_i - p_j| < r_i + r_j``) at some step of the horizon; pairs already overlapping at the conditioning time
  are not counted (recorded cars in queues can overlap their discs).

With K samples per scene two reductions over samples: ``"mean"`` (the metric of one sample, averaged over the K
draws: ADE averaged, miss/collision as the fraction of draws) and ``"best"`` (best-of-K: smallest ADE; a miss
only when every draw misses). Means and standard errors (``std / sqrt(n)``, ``ddof=1``) are over units.

Shapes: predictions ``(S, K, H, N, 2)``, ``future (S, H, N, 2)``, ``future_mask (S, H, N)``, ``present (S, N)``,
``radii (S, N)``, ``start (S, N, 2)`` (positions at T). NumPy in, NumPy out.
"""

from __future__ import annotations

import dataclasses

import numpy as np

MISS_THRESHOLD_M = 1.0
REDUCTIONS = ("mean", "best")


@dataclasses.dataclass(frozen=True)
class TrajectoryMetrics:
    """Summary over units: ``ade`` (m), ``miss_rate`` and ``collision_rate`` as fractions in [0, 1]."""

    ade: float
    ade_se: float
    miss_rate: float
    miss_rate_se: float
    collision_rate: float
    n_units: int
    k: int


def mean_and_se(values: np.ndarray) -> tuple[float, float]:
    """Mean and standard error ``std(ddof=1) / sqrt(n)`` of a 1-D array (SE 0 for a single value, NaN if empty)."""
    values = np.asarray(values, np.float64).ravel()
    if values.size == 0:
        return float("nan"), float("nan")
    if values.size == 1:
        return float(values[0]), 0.0
    return float(values.mean()), float(values.std(ddof=1) / np.sqrt(values.size))


def displacement_errors(pred: np.ndarray, future: np.ndarray) -> np.ndarray:
    """``|pred - future|`` per step: ``(S, K, H, N, 2)``, ``(S, H, N, 2)`` -> ``(S, K, H, N)``."""
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(future, np.float64)[:, None], axis=-1)


def per_sample_errors(
    pred: np.ndarray, future: np.ndarray, future_mask: np.ndarray, present: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per (scene, sample, agent) ADE and max displacement over the first ``horizon`` steps, and the unit mask.

    Returns ``ade (S, K, N)``, ``max_error (S, K, N)`` (0 where not a unit) and ``unit (S, N)`` (present at T and
    observed at least once within the horizon).
    """
    if pred.shape[2] < horizon or future.shape[1] < horizon:
        raise ValueError(f"horizon {horizon} exceeds the predicted ({pred.shape[2]}) or true ({future.shape[1]}) steps")
    err = displacement_errors(pred[:, :, :horizon], future[:, :horizon])
    mask = np.asarray(future_mask[:, :horizon], bool)[:, None]  # (S, 1, H, N)
    count = mask.sum(axis=2)  # (S, 1, N)
    ade = np.where(mask, err, 0.0).sum(axis=2) / np.maximum(count, 1)
    max_error = np.where(mask, err, 0.0).max(axis=2)
    unit = np.asarray(present, bool) & (count[:, 0] > 0)
    return ade, max_error, unit


def collisions(pred: np.ndarray, start: np.ndarray, present: np.ndarray, radii: np.ndarray, horizon: int) -> np.ndarray:
    """Per (scene, sample, agent): collides with another present agent within ``horizon`` steps. ``(S, K, N)``."""
    pos = np.asarray(pred[:, :, :horizon], np.float64)  # (S, K, H, N, 2)
    dist = np.linalg.norm(pos[..., :, None, :] - pos[..., None, :, :], axis=-1)  # (S, K, H, N, N)
    reach = np.asarray(radii, np.float64)[:, :, None] + np.asarray(radii, np.float64)[:, None, :]  # (S, N, N)
    start = np.asarray(start, np.float64)
    start_dist = np.linalg.norm(start[:, :, None] - start[:, None, :], axis=-1)
    pair = np.asarray(present, bool)[:, :, None] & np.asarray(present, bool)[:, None, :]
    n = pair.shape[-1]
    pair = pair & ~np.eye(n, dtype=bool)[None] & (start_dist >= reach)
    hit = (dist < reach[:, None, None]) & pair[:, None, None]
    return hit.any(axis=(2, 4))


def trajectory_metrics(
    pred: np.ndarray,
    future: np.ndarray,
    future_mask: np.ndarray,
    present: np.ndarray,
    radii: np.ndarray,
    start: np.ndarray,
    horizon: int,
    reduction: str = "mean",
    threshold: float = MISS_THRESHOLD_M,
) -> TrajectoryMetrics:
    """ADE / miss rate / collision rate over units for one horizon (steps) and one reduction over the K samples."""
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}; got {reduction!r}")
    pred = np.asarray(pred)
    if pred.ndim != 5:
        raise ValueError(f"predictions must be (S, K, H, N, 2); got shape {pred.shape}")
    ade, max_error, unit = per_sample_errors(pred, future, future_mask, present, horizon)
    miss = max_error > threshold
    hit = collisions(pred, start, present, radii, horizon)
    if reduction == "mean":
        ade_u, miss_u, hit_u = ade.mean(1), miss.mean(1), hit.mean(1)
        k = 1
    else:
        ade_u, miss_u, hit_u = ade.min(1), miss.all(1).astype(np.float64), hit.all(1).astype(np.float64)
        k = pred.shape[1]
    ade_mean, ade_se = mean_and_se(ade_u[unit])
    miss_mean, miss_se = mean_and_se(miss_u[unit])
    coll = float(np.mean(hit_u[unit])) if unit.any() else float("nan")
    return TrajectoryMetrics(
        ade=ade_mean, ade_se=ade_se, miss_rate=miss_mean, miss_rate_se=miss_se, collision_rate=coll,
        n_units=int(unit.sum()), k=k,
    )
