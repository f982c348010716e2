"""The track-file schema, defined once: INTERACTION's columns (what the files hold) and the per-row kinematics
every in-memory track table shares (``training.data.interaction.TrackTable`` read from files,
``training.data.highway.EpisodeRecording`` recorded from highway-env). No numpy at import: the CLI's parsers read
the frame period from here.

Files: ``ROOT/recorded_trackfiles/<scenario>/{vehicle,pedestrian}_tracks_NNN.csv`` at 10 Hz
(``timestamp_ms = FRAME_MS * frame_id``). Vehicles: ``track_id, frame_id, timestamp_ms, [agent_type,] x, y, vx, vy,
psi_rad, length, width`` (``agent_type`` only in newer releases); pedestrians: ``track_id, frame_id, timestamp_ms,
[agent_type,] x, y, vx, vy`` (``psi_rad``, ``length``, ``width`` used if present).
"""

from __future__ import annotations

import dataclasses
import re
from typing import TYPE_CHECKING, ClassVar, TypeVar

if TYPE_CHECKING:
    import numpy as np

FRAME_MS = 100  # INTERACTION is recorded at 10 Hz
FRAME_S = FRAME_MS / 1000.0
FILE_PATTERN = re.compile(r"^(vehicle|pedestrian)_tracks_(\d+)\.csv$")

# Columns of the files.
BASE_COLUMNS = ("track_id", "frame_id", "timestamp_ms", "x", "y", "vx", "vy")
"""What every track file (vehicles and pedestrians) must hold."""
VEHICLE_COLUMNS = BASE_COLUMNS + ("psi_rad", "length", "width")
"""What a vehicle track file must hold."""
OPTIONAL_COLUMNS = ("agent_type", "psi_rad", "length", "width")
"""Read where present (``agent_type`` only in newer releases; pedestrian files may lack the body)."""
TRACK_COLUMNS = BASE_COLUMNS[:3] + ("agent_type",) + VEHICLE_COLUMNS[3:]
"""The vehicle columns of the current release, in its order (what ``training.data.export`` writes)."""
PEDESTRIAN_COLUMNS = BASE_COLUMNS[:3] + ("agent_type",) + BASE_COLUMNS[3:]
"""The pedestrian columns of the current release, in its order."""

_Rows = TypeVar("_Rows", bound="TrackRows")


@dataclasses.dataclass(frozen=True)
class TrackRows:
    """The kinematics of R track rows, in the y-up frame of the files: ``x, y (R,)`` m, ``vx, vy (R,)`` m/s,
    ``psi (R,)`` rad (the file's ``psi_rad``), ``length, width (R,)`` m. Subclasses add their own columns and name
    all their row columns in ``ROW_FIELDS``."""

    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    psi: np.ndarray
    length: np.ndarray
    width: np.ndarray

    ROW_FIELDS: ClassVar[tuple[str, ...]] = ("x", "y", "vx", "vy", "psi", "length", "width")

    def select(self: _Rows, keep: np.ndarray) -> _Rows:
        """The rows where ``keep (R,)`` (bool, or row indices) holds, in every row column."""
        return dataclasses.replace(self, **{name: getattr(self, name)[keep] for name in self.ROW_FIELDS})
