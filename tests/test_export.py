"""Export of simulated rollouts to the INTERACTION layout (the fixture format of the reader tests)."""

import numpy as np

from training.data.export import export_rollout


def test_export_writes_both_layouts_at_10hz(tmp_path):
    t = np.arange(4)[:, None]
    states = np.zeros((4, 2, 4))
    states[..., 0] = 0.5 * t  # agent 0 moves +x, agent 1 (a pedestrian) moves +y
    states[:, 0, 2] = 5.0
    states[:, 1, 3] = 1.0
    present = np.array([[True, False], [True, True], [True, True], [False, True]])
    files = export_rollout(tmp_path, "s", states, present, [3, 4], np.array([4.5, 0]), np.array([1.8, 0]),
                           np.array([0, 1]), first_frame=10, include_agent_type=False, decimals=3)
    assert [f.name for f in files] == ["vehicle_tracks_000.csv", "pedestrian_tracks_000.csv"]
    vehicle = files[0].read_text().splitlines()
    assert vehicle[0] == "track_id,frame_id,timestamp_ms,x,y,vx,vy,psi_rad,length,width"
    assert vehicle[1] == "3,10,1000,0.000,0.000,5.000,0.000,0.000,4.500,1.800"
    assert len(vehicle) == 4
    pedestrian = files[1].read_text().splitlines()
    assert pedestrian[0] == "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy"
    assert pedestrian[1] == "P4,11,1100,pedestrian/bicycle,0.500,0.000,0.000,1.000"
    assert [line.split(",")[1] for line in pedestrian[1:]] == ["11", "12", "13"]
    assert sorted(p.name for p in files[0].parent.iterdir()) == ["pedestrian_tracks_000.csv", "vehicle_tracks_000.csv"]
