"""The free-flow speed profile of the ``free_flow`` desired policy: what speed a driver ALONE on this road keeps.

A ``FreeFlowProfile`` is estimated from a recording's TRAINING split (``training.data.free_flow``), only from
free-flow rows (no other agent near within the horizon): per world cell (``cell_m`` square) and heading bin
(``heading_bins`` over the circle), the median speed of free-flow drivers there. At an agent's state it answers
``desired_speed`` = the cell speed at a point ``lookahead_s`` ahead along its heading; where the training split has
no free-flow driver in that cell (a place or direction never seen, another intersection), the fallback is the
global free-flow median speed, capped by the lateral-acceleration limit of the agent's current turn
(``v <= sqrt(a_lat_max * v / |yaw_rate|)`` where ``|yaw_rate| > TURNING_YAW_RATE``).
The lookup sees only the agent's own state at T (position, speed,
heading, yaw rate) and the profile: never other agents, the future, or its own recent acceleration.

This module holds what a policy needs at run time (NumPy + JSON, no training imports). Policy:
``resp_env.desired.free_flow``.

Shapes: ``xy (..., 2)`` world positions, ``heading``, ``speed``, ``yaw_rate`` ``(...)`` -> ``(...)`` m/s.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from resp_env.atomic import atomic_write_bytes
from resp_env.features import _xp

PROFILE_FILE = "free_flow.json"
TURNING_YAW_RATE = 0.05  # rad/s: below this the fallback applies no turn cap
MIN_LAT_ACCEL = 1.0  # m/s^2: floor of the fitted lateral-acceleration limit (a training split without turns)


@dataclasses.dataclass(frozen=True, eq=False)
class FreeFlowProfile:
    """Median free-flow speed per (cell, heading bin) plus the fallback and the policy gain (module docstring).

    ``speeds (nx, ny, heading_bins)``: m/s, NaN where the training split had fewer than ``min_count`` free-flow
    rows; ``origin (2,)``: world position of cell (0, 0)'s corner; ``gain``: the feedback gain k (1/s) of
    ``free_flow`` fitted on the same rows; ``fit``: JSON-able record of how it was fitted (counts, errors).
    """

    origin: tuple[float, float]
    cell_m: float
    heading_bins: int
    speeds: np.ndarray
    global_speed: float
    lat_accel_max: float
    gain: float
    lookahead_s: float
    fit: dict = dataclasses.field(default_factory=dict)

    def _fingerprint(self) -> tuple:
        # Equal and hashed by content (its grid included), so a ``resp_env.desired.DesiredPolicy`` holding it is
        # a valid static jit argument and two loads of one file are the same policy.
        speeds = np.ascontiguousarray(self.speeds, np.float64)
        return (tuple(self.origin), self.cell_m, self.heading_bins, speeds.shape, speeds.tobytes(), self.global_speed,
                self.lat_accel_max, self.gain, self.lookahead_s)

    def __eq__(self, other) -> bool:
        return isinstance(other, FreeFlowProfile) and self._fingerprint() == other._fingerprint()

    def __hash__(self) -> int:
        return hash(self._fingerprint())

    def cell_speed(self, xy, heading):
        """The cell's median speed at ``xy`` in direction ``heading`` (NaN where unknown or off the grid).
        NumPy in, NumPy out; JAX in, JAX out (traceable: the rollouts look it up every step)."""
        xp = _xp(xy, heading)
        speeds = xp.asarray(self.speeds, dtype=xp.float32 if xp is not np else np.float64)
        idx = xp.floor((xy - xp.asarray(self.origin, dtype=speeds.dtype)) / self.cell_m).astype(xp.int32)
        nx, ny, _ = self.speeds.shape
        inside = (idx[..., 0] >= 0) & (idx[..., 0] < nx) & (idx[..., 1] >= 0) & (idx[..., 1] < ny)
        hb = heading_bin(heading, self.heading_bins)
        ix, iy = xp.clip(idx[..., 0], 0, nx - 1), xp.clip(idx[..., 1], 0, ny - 1)
        return xp.where(inside, speeds[ix, iy, hb], xp.nan)

    def desired_speed(self, xy, heading, speed, yaw_rate):
        """``desired_speed (...)`` of agents at world ``xy (..., 2)`` (module docstring); NumPy or JAX."""
        xp = _xp(xy, heading, speed, yaw_rate)
        direction = xp.stack([xp.cos(heading), xp.sin(heading)], -1)
        ahead = xy + direction * (xp.maximum(speed, 1.0) * self.lookahead_s)[..., None]
        cell = self.cell_speed(ahead, heading)
        turning = xp.abs(yaw_rate) > TURNING_YAW_RATE
        cap = xp.sqrt(self.lat_accel_max * xp.maximum(speed, 0.5) / xp.maximum(xp.abs(yaw_rate), TURNING_YAW_RATE))
        fallback = xp.where(turning, xp.minimum(self.global_speed, cap), self.global_speed)
        return xp.where(xp.isfinite(cell), cell, fallback)

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        out["speeds"] = [[[None if not np.isfinite(v) else float(v) for v in hb] for hb in row]
                         for row in self.speeds]
        out["origin"] = list(self.origin)
        return out

    @classmethod
    def from_json(cls, values: dict) -> "FreeFlowProfile":
        values = dict(values)
        values["speeds"] = np.array([[[np.nan if v is None else v for v in hb] for hb in row] for row in values["speeds"]],
                                    np.float64).reshape(-1, *np.shape(values["speeds"])[1:])
        values["origin"] = tuple(values["origin"])
        return cls(**values)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        atomic_write_bytes(path, json.dumps(self.to_json()).encode())
        return path

    @classmethod
    def load(cls, path: str | Path) -> "FreeFlowProfile":
        return cls.from_json(json.loads(Path(path).read_text()))


def heading_bin(heading, bins: int):
    """Bin index ``(...)`` of ``heading`` (rad), bins centred on 0, 2 pi / bins, ... (NumPy or JAX)."""
    xp = _xp(heading)
    width = 2 * np.pi / bins
    return (xp.floor((xp.mod(heading, 2 * np.pi) + width / 2) / width) % bins).astype(xp.int32)

