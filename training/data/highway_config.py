"""How a highway-env recording is made (``HighwayConfig``), without numpy or highway-env: ``resp data highway``'s
parser takes its defaults from here (the recorder is ``training.data.highway``)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from training.data.track_schema import FRAME_S

SUMMARY_NAME = "highway_summary.json"


@dataclasses.dataclass(frozen=True)
class HighwayConfig:
    """How a recording is made; stored in the summary JSON.

    ``duration_s``: recorded time per episode (frames = round(duration_s / 0.1)); ``spawn_rate_per_s``: expected
    spawn attempts per second (highway-env's default, 0.6 per step at 1 Hz); ``initial_vehicle_count``:
    highway-env's reset population; the remaining fields define incidents (``training.data.highway``'s docstring).
    """

    duration_s: float = 60.0
    scenario: str = "highway_intersection"
    spawn_rate_per_s: float = 0.6
    initial_vehicle_count: int = 10
    gridlock_speed_mps: float = 0.5
    gridlock_s: float = 5.0
    gridlock_radius_m: float = 20.0
    window_margin_s: float = 3.0
    drop_incidents: bool = False

    @property
    def n_frames(self) -> int:
        return int(round(self.duration_s / FRAME_S))

    def validate(self) -> None:
        if not math.isfinite(self.duration_s) or self.n_frames < 1:
            raise ValueError(f"duration must be at least {FRAME_S} s (one frame), got {self.duration_s}")
        if not 0.0 <= self.spawn_rate_per_s * FRAME_S <= 1.0:
            raise ValueError(f"spawn rate must be in [0, {1 / FRAME_S:g}] per second, got {self.spawn_rate_per_s}")
        if not self.scenario or Path(self.scenario).name != self.scenario:
            raise ValueError(f"scenario must be a plain directory name, got {self.scenario!r}")
        if self.gridlock_s <= 0 or self.window_margin_s < 0 or self.gridlock_radius_m <= 0:
            raise ValueError("gridlock_s and gridlock_radius_m must be positive, window_margin_s non-negative")
