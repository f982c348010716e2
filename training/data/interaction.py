"""Reader of INTERACTION track files (``ROOT/recorded_trackfiles/<scenario>/{vehicle,pedestrian}_tracks_NNN.csv``).

Accepted layouts (column order is free, extra columns are ignored):

- vehicles: ``track_id, frame_id, timestamp_ms, [agent_type,] x, y, vx, vy, psi_rad, length, width``
  (``agent_type`` only in newer releases);
- pedestrians: ``track_id, frame_id, timestamp_ms, [agent_type,] x, y, vx, vy`` (``psi_rad``, ``length``,
  ``width`` used if present). Ids are strings (``P4``); a track is identified by (file, track_id).

Errors (``InteractionFormatError``, a ``ValueError`` whose message starts with ``file:line:``): zero-byte file,
missing columns, a row with the wrong number of fields (a truncated last line says so), non-numeric values, a
non-integer frame_id, a duplicated (track_id, frame_id), frames of a track out of order in the file, timestamps
that disagree with 10 Hz frames.

Skipped with a reason, never silently (``ReadSummary.skipped`` counts them, ``skipped_examples`` gives the first
``file:line`` of each reason): rows with a non-finite number (``nan``/``inf``) in a field the pipeline uses
(``non_finite_value``), blank lines (``blank_line``).

Gap policy: frames missing inside a track are *not* interpolated. The track stays one track; its missing steps
are unobserved (masks are False there in scenes) and finite differences never span a gap
(``ReadSummary.gaps`` / ``gap_frames`` count them). Headings of rows without ``psi_rad`` come from the velocity
(``resp_env.features.heading_from_velocity``).
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
from collections import Counter
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from resp_env.features import heading_from_velocity
from resp_env.sample import AGENT_TYPE_PEDESTRIAN, AGENT_TYPE_VEHICLE
from training.data.track_schema import (  # noqa: F401  (FRAME_MS re-exported: its readers import it from here)
    BASE_COLUMNS,
    FILE_PATTERN,
    FRAME_MS,
    OPTIONAL_COLUMNS,
    VEHICLE_COLUMNS,
    TrackRows,
)
from training.progress import progress_bar

MAX_EXAMPLES = 10


class InteractionFormatError(ValueError):
    """A malformed track file; the message names the file and (where there is one) the line."""


@dataclasses.dataclass
class ReadSummary:
    """What was read, and everything that was not used, with the reason.

    ``files``: per file ``{"path", "kind", "rows", "kept", "tracks", "sha256"}``; ``skipped``: reason -> row count;
    ``skipped_examples``: reason -> first ``file:line`` locations; ``gaps``/``gap_frames``: number of gaps in
    tracks and of frames missing in them; ``agent_types``: raw agent_type string (or ``<vehicle file>`` /
    ``<pedestrian file>`` where the column is absent) -> row count.
    """

    files: list[dict] = dataclasses.field(default_factory=list)
    skipped: Counter = dataclasses.field(default_factory=Counter)
    skipped_examples: dict[str, list[str]] = dataclasses.field(default_factory=dict)
    gaps: int = 0
    gap_frames: int = 0
    agent_types: Counter = dataclasses.field(default_factory=Counter)

    def skip(self, reason: str, count: int, locations: Iterable[str]) -> None:
        if count <= 0:
            return
        self.skipped[reason] += int(count)
        examples = self.skipped_examples.setdefault(reason, [])
        for loc in locations:
            if len(examples) >= MAX_EXAMPLES:
                break
            examples.append(loc)

    @property
    def rows_read(self) -> int:
        return sum(f["rows"] for f in self.files)

    def to_json(self) -> dict:
        return {
            "files": self.files,
            "rows_read": self.rows_read,
            "skipped": dict(self.skipped),
            "skipped_examples": self.skipped_examples,
            "gaps": self.gaps,
            "gap_frames": self.gap_frames,
            "agent_types": dict(self.agent_types),
        }


@dataclasses.dataclass(frozen=True)
class TrackTable(TrackRows):
    """All observations, one row each, sorted by (track, frame). R rows, K tracks, F files.

    Row columns ``(R,)``: the kinematics of ``TrackRows`` (``psi`` recorded, or from velocity where the file has
    none; ``length, width`` NaN where the file has none), ``track`` (int, index into the track arrays), ``frame``
    (int frame_id), ``line`` (1-based line in its file). Track columns ``(K,)``: ``track_id`` (str), ``source``
    (file index), ``agent_type`` (0 vehicle, 1 pedestrian/bicycle). ``files (F,)``: file paths.
    """

    track: np.ndarray
    frame: np.ndarray
    line: np.ndarray
    track_id: np.ndarray
    source: np.ndarray
    agent_type: np.ndarray
    files: tuple[str, ...]

    ROW_FIELDS = ("track", "frame") + TrackRows.ROW_FIELDS + ("line",)
    TRACK_FIELDS = ("track_id", "source", "agent_type")

    @property
    def n_rows(self) -> int:
        return int(self.track.shape[0])

    @property
    def n_tracks(self) -> int:
        return int(self.track_id.shape[0])

    def runs(self) -> tuple[np.ndarray, np.ndarray]:
        """Start and stop rows ``(n_runs,)`` each of the contiguous runs (same track, consecutive frames)."""
        cont = (self.track[1:] == self.track[:-1]) & (np.diff(self.frame) == 1)
        breaks = np.flatnonzero(~cont) + 1
        return np.r_[0, breaks], np.r_[breaks, self.n_rows]

    @property
    def row_source(self) -> np.ndarray:
        return self.source[self.track]

    @property
    def row_agent_type(self) -> np.ndarray:
        return self.agent_type[self.track]

    def to_arrays(self, prefix: str = "track_table.") -> dict[str, np.ndarray]:
        out = {prefix + name: getattr(self, name) for name in self.ROW_FIELDS + self.TRACK_FIELDS}
        out[prefix + "files"] = np.asarray(self.files, dtype=str)
        return out

    @classmethod
    def from_arrays(cls, arrays, prefix: str = "track_table.") -> "TrackTable":
        fields = {name: np.asarray(arrays[prefix + name]) for name in cls.ROW_FIELDS + cls.TRACK_FIELDS}
        return cls(files=tuple(str(f) for f in arrays[prefix + "files"]), **fields)

    @classmethod
    def concatenate(cls, tables: Sequence["TrackTable"]) -> "TrackTable":
        """Tables of different files into one (track and file indices renumbered)."""
        rows = {name: [] for name in cls.ROW_FIELDS + cls.TRACK_FIELDS}
        files: list[str] = []
        track_offset = 0
        for table in tables:
            for name in cls.ROW_FIELDS + cls.TRACK_FIELDS:
                value = getattr(table, name)
                if name == "track":
                    value = value + track_offset
                elif name == "source":
                    value = value + len(files)
                rows[name].append(value)
            track_offset += table.n_tracks
            files.extend(table.files)
        if not tables:
            empty = {name: np.zeros(0, np.float64) for name in cls.ROW_FIELDS}
            empty.update(track=np.zeros(0, np.int64), frame=np.zeros(0, np.int64), line=np.zeros(0, np.int64))
            return cls(track_id=np.zeros(0, str), source=np.zeros(0, np.int64), agent_type=np.zeros(0, np.int8),
                       files=(), **empty)
        return cls(files=tuple(files), **{name: np.concatenate(v) for name, v in rows.items()})


def _error(path: Path, line: int | None, message: str) -> InteractionFormatError:
    where = f"{path}:{line}" if line is not None else f"{path}"
    return InteractionFormatError(f"{where}: {message}")


def file_kind(path: Path) -> str:
    """``"vehicle"`` or ``"pedestrian"`` from the file name (``vehicle_tracks_000.csv``)."""
    match = FILE_PATTERN.match(Path(path).name)
    if match is None:
        raise InteractionFormatError(
            f"{path}: not an INTERACTION track file name (expected vehicle_tracks_NNN.csv or pedestrian_tracks_NNN.csv)"
        )
    return match.group(1)


def _parse_numbers(path: Path, column: str, values: Sequence[str], lines: np.ndarray) -> np.ndarray:
    try:
        return np.asarray(values, dtype=np.float64)
    except ValueError:
        pass
    for value, line in zip(values, lines):
        try:
            float(value)
        except ValueError:
            raise _error(path, int(line), f"non-numeric value {value!r} in column {column!r}") from None
    raise _error(path, None, f"non-numeric value in column {column!r}")  # unreachable: some value failed above


def _agent_type_codes(raw: np.ndarray) -> np.ndarray:
    lowered = np.char.lower(raw.astype(str))
    is_ped = (np.char.find(lowered, "pedestrian") >= 0) | (np.char.find(lowered, "bicycle") >= 0)
    return np.where(is_ped, AGENT_TYPE_PEDESTRIAN, AGENT_TYPE_VEHICLE).astype(np.int8)


def read_track_file(path: str | Path, source_index: int = 0, summary: ReadSummary | None = None) -> TrackTable:
    """Read one track file into a ``TrackTable`` (its ``source`` column is ``source_index``; ``concatenate``
    renumbers sources by file position, so pass 0 when the tables are concatenated).

    Records what it read and skipped in ``summary`` (a fresh one if ``None``). Raises ``InteractionFormatError``.
    """
    path = Path(path)
    summary = ReadSummary() if summary is None else summary
    kind = file_kind(path)
    raw_bytes = path.read_bytes()
    if not raw_bytes.strip():
        raise _error(path, None, "empty file (no header, no rows)")
    try:
        text = raw_bytes.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise _error(path, None, f"not a UTF-8 text CSV file (byte {err.start} is {raw_bytes[err.start]:#04x}: binary?)") from None
    if "\x00" in text:
        raise _error(path, None, "not a text CSV file (NUL bytes: binary?)")
    ends_with_newline = text.endswith("\n") or text.endswith("\r")
    rows = list(csv.reader(io.StringIO(text)))
    header = [h.strip() for h in rows[0]]
    required = VEHICLE_COLUMNS if kind == "vehicle" else BASE_COLUMNS
    missing = [c for c in required if c not in header]
    if missing:
        raise _error(path, 1, f"missing column(s) {', '.join(missing)} (header: {','.join(header)})")
    duplicated = sorted({c for c in header if header.count(c) > 1})
    if duplicated:
        raise _error(path, 1, f"duplicated column(s) {', '.join(duplicated)}")
    n_fields = len(header)
    data: list[list[str]] = []
    data_lines: list[int] = []
    blank_lines: list[int] = []
    n_rows = len(rows)
    for index in range(1, n_rows):
        row = rows[index]
        line = index + 1  # csv rows map 1:1 to lines: INTERACTION files never quote newlines
        if not row or (len(row) == 1 and not row[0].strip()):
            blank_lines.append(line)
            continue
        if len(row) != n_fields:
            last = index == n_rows - 1
            hint = " (truncated last line?)" if last and (not ends_with_newline or len(row) < n_fields) else ""
            raise _error(path, line, f"{len(row)} fields, expected {n_fields} ({','.join(header)}){hint}")
        data.append(row)
        data_lines.append(line)
    if not data:
        raise _error(path, None, "header only: no data rows")
    summary.skip("blank_line", len(blank_lines), (f"{path}:{ln}" for ln in blank_lines))
    lines = np.asarray(data_lines, dtype=np.int64)
    columns = {name: [r[i].strip() for r in data] for i, name in enumerate(header) if name in required + OPTIONAL_COLUMNS}

    numeric = {}
    for name in required[1:] + tuple(c for c in ("psi_rad", "length", "width") if c in columns and c not in required):
        numeric[name] = _parse_numbers(path, name, columns[name], lines)
    frames_f = numeric.pop("frame_id")
    finite_frames = np.isfinite(frames_f)
    bad_frame = ~finite_frames | (np.where(finite_frames, frames_f, 0) != np.round(np.where(finite_frames, frames_f, 0)))
    if bad_frame.any():
        i = int(np.argmax(bad_frame))
        raise _error(path, int(lines[i]), f"frame_id {columns['frame_id'][i]!r} is not an integer")
    frames = frames_f.astype(np.int64)
    track_strings = np.asarray(columns["track_id"], dtype=str)
    if (np.char.str_len(track_strings) == 0).any():
        i = int(np.argmax(np.char.str_len(track_strings) == 0))
        raise _error(path, int(lines[i]), "empty track_id")

    # Duplicates anywhere in a track, then frame order per track in file order (errors, before any skipping).
    track_names, track_of_row = np.unique(track_strings, return_inverse=True)
    by_frame = np.lexsort((lines, frames, track_of_row))
    dup = (track_of_row[by_frame][1:] == track_of_row[by_frame][:-1]) & (np.diff(frames[by_frame]) == 0)
    if dup.any():
        k = int(np.argmax(dup))
        first, second = by_frame[k], by_frame[k + 1]
        raise _error(path, int(lines[second]), f"duplicated (track_id, frame_id) = ({track_strings[second]}, "
                                                f"{frames[second]}), first at line {lines[first]}")
    order = np.lexsort((lines, track_of_row))
    same_track = track_of_row[order][1:] == track_of_row[order][:-1]
    step = np.diff(frames[order])
    bad = same_track & (step < 0)
    if bad.any():
        k = int(np.argmax(bad))
        first, second = order[k], order[k + 1]
        raise _error(path, int(lines[second]),
                     f"frames out of order in track {track_strings[second]}: frame {frames[second]} after frame "
                     f"{frames[first]} (line {lines[first]})")
    timestamps = numeric.pop("timestamp_ms")
    dts = np.diff(timestamps[order])
    bad_clock = same_track & np.isfinite(dts) & (np.abs(dts - FRAME_MS * step) > 1.0)
    if bad_clock.any():
        k = int(np.argmax(bad_clock))
        raise _error(path, int(lines[order[k + 1]]),
                     f"timestamp_ms advances {dts[k]:g} ms over {step[k]} frame(s); expected {FRAME_MS} ms per frame (10 Hz)")

    used = [numeric[c] for c in ("x", "y", "vx", "vy")]
    if kind == "vehicle":
        used += [numeric[c] for c in ("psi_rad", "length", "width")]
    finite = np.all(np.isfinite(np.stack(used)), axis=0)
    summary.skip("non_finite_value", int((~finite).sum()), (f"{path}:{ln}" for ln in lines[~finite]))

    if "agent_type" in columns:
        raw_types = np.asarray(columns["agent_type"], dtype=str)
        summary.agent_types.update(Counter(raw_types[finite].tolist()))
        row_type = _agent_type_codes(raw_types)
    else:
        summary.agent_types[f"<{kind} file>"] += int(finite.sum())
        row_type = np.full(len(data), AGENT_TYPE_VEHICLE if kind == "vehicle" else AGENT_TYPE_PEDESTRIAN, np.int8)

    keep = order[finite[order]]  # sorted by (track, frame), since frames increase within a track
    kept_tracks, track_index = np.unique(track_of_row[keep], return_inverse=True)
    track_type = np.zeros(len(kept_tracks), np.int8)
    track_type[track_index] = row_type[keep]  # a track keeps one type (its last row's; types never change)

    def col(name: str) -> np.ndarray:
        return numeric[name][keep] if name in numeric else np.full(len(keep), np.nan)

    vx, vy = col("vx"), col("vy")
    psi = col("psi_rad")
    no_psi = ~np.isfinite(psi)
    if no_psi.any():
        psi = np.where(no_psi, _heading_per_track(track_index, vx, vy), psi)
    kept_frames = frames[keep]
    same = track_index[1:] == track_index[:-1]
    jumps = np.diff(kept_frames)
    gap = same & (jumps > 1)
    summary.gaps += int(gap.sum())
    summary.gap_frames += int((jumps[gap] - 1).sum())
    summary.files.append({
        "path": str(path), "kind": kind, "rows": len(data), "kept": int(len(keep)), "tracks": int(len(kept_tracks)),
        "sha256": hashlib.sha256(raw_bytes).hexdigest(),
    })
    return TrackTable(
        track=track_index.astype(np.int64), frame=kept_frames, x=col("x"), y=col("y"), vx=vx, vy=vy, psi=psi,
        length=col("length"), width=col("width"), line=lines[keep],
        track_id=track_names[kept_tracks], source=np.full(len(kept_tracks), source_index, np.int64),
        agent_type=track_type, files=(str(path),),
    )


def _heading_per_track(track: np.ndarray, vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    """``heading_from_velocity`` along each track's rows (rows sorted by track, then frame)."""
    out = np.zeros_like(vx)
    bounds = np.flatnonzero(np.diff(track)) + 1
    for start, stop in zip(np.r_[0, bounds], np.r_[bounds, len(track)]):
        vel = np.stack([vx[start:stop], vy[start:stop]], -1)[:, None, :]
        out[start:stop] = heading_from_velocity(vel, np.ones(vel.shape[:-1], bool))[:, 0]
    return out


def scenario_files(root: str | Path, scenario: str, files: Sequence[str] | None = None) -> list[Path]:
    """The track files of ``ROOT/recorded_trackfiles/<scenario>/`` (all, sorted, or the named ones)."""
    directory = Path(root) / "recorded_trackfiles" / scenario
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no such scenario directory (expected ROOT/recorded_trackfiles/<scenario>)")
    if files:
        paths = [directory / name for name in files]
        for p in paths:
            file_kind(p)
            if not p.is_file():
                raise FileNotFoundError(f"{p}: no such track file")
        return paths
    paths = sorted(p for p in directory.iterdir() if FILE_PATTERN.match(p.name))
    if not paths:
        raise FileNotFoundError(f"{directory}: no vehicle_tracks_NNN.csv or pedestrian_tracks_NNN.csv files")
    return paths


def read_scenario(
    root: str | Path, scenario: str, files: Sequence[str] | None = None, progress: bool = False
) -> tuple[TrackTable, ReadSummary]:
    """Read all (or the named) track files of a scenario into one ``TrackTable`` and a ``ReadSummary``.

    Vehicle and pedestrian files of the same recording number are one recording (they share frames); the
    ``source`` of a track is its file, the recording is ``recording_of_file``.
    """
    paths = scenario_files(root, scenario, files)
    summary = ReadSummary()
    tables = [read_track_file(p, 0, summary) for p in progress_bar(paths, desc="read", disable=not progress)]
    return TrackTable.concatenate(tables), summary


def recording_of_file(files: Sequence[str]) -> np.ndarray:
    """Recording index of each file: ``vehicle_tracks_003.csv`` and ``pedestrian_tracks_003.csv`` share one."""
    numbers = []
    for f in files:
        match = FILE_PATTERN.match(Path(f).name)
        numbers.append((str(Path(f).parent), match.group(2) if match else Path(f).name))
    unique = {key: i for i, key in enumerate(dict.fromkeys(numbers))}
    return np.asarray([unique[k] for k in numbers], np.int64)
