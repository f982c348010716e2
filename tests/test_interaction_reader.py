"""INTERACTION reader: exported simulator rollouts come back exactly; malformed files give clear errors."""

from pathlib import Path

import numpy as np
import pytest

from training.data.export import export_rollout, filtered_rollout
from training.data.interaction import InteractionFormatError, read_scenario, read_track_file

VEHICLE_HEADER_OLD = "track_id,frame_id,timestamp_ms,x,y,vx,vy,psi_rad,length,width"
VEHICLE_HEADER_NEW = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"


def crossing_rollout(n_steps=40):
    """Three cars at a crossing and a pedestrian; car 3 arrives late, the pedestrian leaves early."""
    x0 = np.array([[-12.0, 0.3, 5.0, 0.0], [0.2, -12.0, 0.0, 5.0], [-25.0, -0.2, 6.0, 0.0], [3.0, 6.0, -1.2, 0.1]])
    present = np.ones((n_steps, 4), bool)
    present[:8, 2] = False
    present[30:, 3] = False
    states, controls = filtered_rollout(x0, np.array([1.0, 0.3, 0.6, 2.0]), np.array([0.9, 0.9, 0.9, 0.5]),
                                        n_steps, present=present, desired_speed=6.0)
    return states, controls, present


def write_csv(tmp_path: Path, name: str, lines: list[str], newline_at_end=True) -> Path:
    path = tmp_path / "recorded_trackfiles" / "s" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + ("\n" if newline_at_end else ""))
    return path


def vehicle_rows(track="1", frames=(1, 2, 3)):
    return [f"{track},{f},{100 * f},{0.5 * f:.3f},1.000,5.000,0.000,0.000,4.500,1.800" for f in frames]


def test_exported_rollout_reads_back_states(tmp_path):
    states, _, present = crossing_rollout()
    ids = [7, 8, 9, 4]
    export_rollout(tmp_path, "cross", states, present, ids, np.full(4, 4.5), np.full(4, 1.8), np.array([0, 0, 0, 1]))
    table, summary = read_scenario(tmp_path, "cross")
    assert table.n_rows == present.sum()
    assert sorted(table.track_id.tolist()) == ["7", "8", "9", "P4"]
    assert summary.skipped == {} and summary.gaps == 0
    assert summary.agent_types == {"car": present[:, :3].sum(), "pedestrian/bicycle": present[:, 3].sum()}
    for n, tid in enumerate(["7", "8", "9", "P4"]):
        k = table.track_id.tolist().index(tid)
        rows = table.track == k
        t = table.frame[rows] - 1
        np.testing.assert_array_equal(t, np.flatnonzero(present[:, n]))
        got = np.stack([table.x[rows], table.y[rows], table.vx[rows], table.vy[rows]], -1)
        np.testing.assert_allclose(got, states[t, n], atol=1e-6)
        assert table.agent_type[k] == (1 if tid == "P4" else 0)
    ped = table.track == table.track_id.tolist().index("P4")
    assert np.all(np.isnan(table.width[ped]))  # pedestrian files carry no size
    np.testing.assert_allclose(table.psi[ped], np.arctan2(table.vy[ped], table.vx[ped]), atol=1e-6)


def test_file_without_agent_type_and_pedestrian_file_load(tmp_path):
    write_csv(tmp_path, "vehicle_tracks_000.csv", [VEHICLE_HEADER_OLD] + vehicle_rows())
    write_csv(tmp_path, "pedestrian_tracks_000.csv", [
        "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy",
        "P4,2,200,pedestrian/bicycle,3.0,4.0,0.0,1.0",
        "P4,3,300,pedestrian/bicycle,3.0,4.1,0.0,1.0",
    ])
    table, summary = read_scenario(tmp_path, "s")
    types = dict(zip(table.track_id.tolist(), table.agent_type.tolist()))
    assert types == {"1": 0, "P4": 1}
    assert summary.agent_types == {"<vehicle file>": 3, "pedestrian/bicycle": 2}
    pedestrian = table.track == table.track_id.tolist().index("P4")
    np.testing.assert_allclose(table.psi[pedestrian], np.pi / 2)
    np.testing.assert_allclose(table.psi[~pedestrian], 0.0)


@pytest.mark.parametrize(
    "lines, newline, match",
    [
        ([VEHICLE_HEADER_OLD.replace(",vy", "")] + [r.rsplit(",", 7)[0] + ",0,0,4.5,1.8" for r in vehicle_rows()],
         True, r"vehicle_tracks_000.csv:1: missing column\(s\) vy"),
        ([VEHICLE_HEADER_OLD] + vehicle_rows()[:1] + ["1,2,200,abc,1.0,5.0,0.0,0.0,4.5,1.8"], True,
         r"vehicle_tracks_000.csv:3: non-numeric value 'abc' in column 'x'"),
        ([VEHICLE_HEADER_OLD] + vehicle_rows() + vehicle_rows(frames=(2,)), True,
         r"vehicle_tracks_000.csv:5: duplicated \(track_id, frame_id\) = \(1, 2\), first at line 3"),
        ([VEHICLE_HEADER_OLD] + vehicle_rows(frames=(1, 3, 2)), True,
         r"vehicle_tracks_000.csv:4: frames out of order in track 1: frame 2 after frame 3"),
        ([VEHICLE_HEADER_OLD] + vehicle_rows() + ["1,4,400,2.0,1.0,5."], False,
         r"vehicle_tracks_000.csv:5: 6 fields, expected 10 .*\(truncated last line\?\)"),
        ([VEHICLE_HEADER_OLD] + vehicle_rows(frames=(1,)) + ["1,2,250,0.5,1.0,5.0,0.0,0.0,4.5,1.8"], True,
         r"vehicle_tracks_000.csv:3: timestamp_ms advances 150 ms over 1 frame"),
        ([VEHICLE_HEADER_OLD] + vehicle_rows(frames=(1,)) + ["1,2.5,250,0.5,1.0,5.0,0.0,0.0,4.5,1.8"], True,
         r"vehicle_tracks_000.csv:3: frame_id '2.5' is not an integer"),
    ],
    ids=["missing_column", "bad_number", "duplicate_row", "out_of_order", "truncated_last_line", "not_10hz",
         "fractional_frame"],
)
def test_malformed_files_name_file_and_line(tmp_path, lines, newline, match):
    path = write_csv(tmp_path, "vehicle_tracks_000.csv", lines, newline_at_end=newline)
    with pytest.raises(InteractionFormatError, match=match):
        read_track_file(path)


def test_empty_file_is_an_error(tmp_path):
    path = write_csv(tmp_path, "vehicle_tracks_000.csv", [], newline_at_end=False)
    with pytest.raises(InteractionFormatError, match=r"vehicle_tracks_000.csv: empty file"):
        read_track_file(path)


def test_skipped_rows_and_gaps_are_reported(tmp_path):
    rows = vehicle_rows(frames=(1, 2, 3, 6, 7))
    rows[1] = rows[1].replace("5.000", "nan", 1)  # vx of frame 2
    path = write_csv(tmp_path, "vehicle_tracks_000.csv", [VEHICLE_HEADER_OLD] + rows + [""])
    table, summary = read_scenario(tmp_path, "s")
    assert summary.skipped == {"non_finite_value": 1, "blank_line": 1}
    assert summary.skipped_examples["non_finite_value"] == [f"{path}:3"]
    assert table.frame.tolist() == [1, 3, 6, 7]
    assert (summary.gaps, summary.gap_frames) == (2, 3)  # 1 -> 3 (frame 2 skipped) and 3 -> 6
    assert summary.files[0]["rows"] == 5 and summary.files[0]["kept"] == 4


def test_unknown_file_name_and_missing_scenario(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such scenario directory"):
        read_scenario(tmp_path, "nowhere")
    path = write_csv(tmp_path, "tracks.csv", [VEHICLE_HEADER_NEW])
    with pytest.raises(InteractionFormatError, match="not an INTERACTION track file name"):
        read_track_file(path)
