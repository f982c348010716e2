"""Lanelet2 maps and routes (training.data.maps, training.data.routes) on the project's own crossing fixture.

References are independent of the matcher: the fixture's geometry (``training/data/crossing_map.py``, the intersection
scenario's roads) gives each route's lanelet ids, stop line and conflict points in closed form; tracks are
exported in the INTERACTION layout and read back by the real-data reader. Tolerances: positions are written with
3 decimals (1e-3 m); the scenario's turn routes are chords of the fixture's arcs (5 segments per quarter circle of
radius 6 or 10 m: sagitta at most 10 (1 - cos 9 deg) = 0.12 m), so lateral distances on turns stay below 0.13 m.
"""

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from training.data.crossing_map import write_crossing_map
from scenarios.intersection import ROUTES, IntersectionConfig, route_table
from training.cli import main
from training.data.cache import load_scene_set, read_metadata, save_scene_set
from training.data.export import export_rollout
from training.data.interaction import read_scenario
from training.data.maps import MapError, default_map_path, load_map
from resp_env.conflict_point import path_meeting
from training.data.routes import (RouteConfig, format_route_stats, match_routes, resample_polyline,
                                  route_stats)

pytest.importorskip("lanelet2")
SCENARIO = "cross"
SPEED = 5.0  # m/s
DT = 0.1


def _expected_lanelets(arm: int, route: str) -> list[int]:
    """The fixture's lanelet ids of a route: incoming, connector, the exit arm's outgoing lanelet."""
    exit_arm = {"straight": (arm + 2) % 4, "left": (arm + 3) % 4, "right": (arm + 1) % 4}[route]
    return [1000 * (arm + 1), 1000 * (arm + 1) + 2 + ROUTES.index(route), 1000 * (exit_arm + 1) + 1]


def _drive(route: np.ndarray, n_steps: int, lateral: float = 0.0, start: float = 0.0):
    """States ``(n_steps, 4)`` and heading ``(n_steps,)`` of an agent at SPEED along the polyline ``route (W, 2)``,
    ``lateral`` m to its left, from arc length ``start``."""
    seg = np.diff(route, axis=0)
    keep = np.hypot(*seg.T) > 1e-9
    route = np.vstack([route[:1], route[1:][keep]])
    seg = np.diff(route, axis=0)
    length = np.hypot(*seg.T)
    arc = np.r_[0.0, np.cumsum(length)]
    s = np.clip(start + SPEED * DT * np.arange(n_steps), 0.0, arc[-1] - 1e-6)
    k = np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(seg) - 1)
    direction = seg[k] / length[k, None]
    normal = np.stack([-direction[:, 1], direction[:, 0]], -1)
    position = route[k] + (s - arc[k])[:, None] * direction + lateral * normal
    return np.column_stack([position, SPEED * direction]), np.arctan2(direction[:, 1], direction[:, 0])


def _export_routes(root, lateral: float = 0.0, n_steps: int = 150):
    """One agent per (arm, route) of the scenario's route table, exported as one recording; returns the expected
    lanelet ids per track id."""
    table = route_table(IntersectionConfig())
    states, psi, expected = [], [], {}
    for arm in range(4):
        for r, name in enumerate(ROUTES):
            x, heading = _drive(table[arm, r], n_steps, lateral)
            states.append(x)
            psi.append(heading)
            expected[str(len(states))] = _expected_lanelets(arm, name)
    states = np.stack(states, axis=1)
    n = states.shape[1]
    export_rollout(root, SCENARIO, states, np.ones((n_steps, n), bool), list(range(1, n + 1)), np.full(n, 4.5),
                   np.full(n, 1.8), np.zeros(n, int), psi=np.stack(psi, axis=1), decimals=3)
    return expected


@pytest.fixture(scope="module")
def crossing(tmp_path_factory):
    root = tmp_path_factory.mktemp("crossing")
    expected = _export_routes(root)
    path = write_crossing_map(default_map_path(root, SCENARIO))
    table, _ = read_scenario(root, SCENARIO)
    road = load_map(path)
    return root, expected, table, road, match_routes(table, road)


def test_fixture_map_reads_with_routing_and_regulatory_elements(crossing, tmp_path):
    _, _, _, road, _ = crossing
    assert len(road.centerlines) == 20 and road.repaired == [] and road.dropped == [] and road.load_errors == []
    np.testing.assert_allclose(road.centerlines[1000][[0, -1]], [[-40, -2], [-8, -2]], atol=1e-3)  # UTM at (0, 0)
    assert sorted(int(ll.id) for ll in road.graph.following(road.lanelet(1000))) == [1002, 1003, 1004]
    (element,) = road.regulatory_elements
    assert element["subtype"] == "all_way_stop" and sorted(element["yield"]) == [1000, 2000, 3000, 4000]
    assert sorted(road.yield_stop) == [1000, 2000, 3000, 4000]
    np.testing.assert_allclose(np.sort(road.stop_lines[road.yield_stop[1000]].points[:, 1]), [-4, 0], atol=1e-3)
    priority = load_map(write_crossing_map(tmp_path / "priority.osm", rule="right_of_way"))
    assert sorted(priority.yield_stop) == [2000, 4000]  # south and north yield; west and east have priority
    assert all(e["subtype"] == "right_of_way" and sorted(e["right_of_way"]) == [1000, 3000]
               for e in priority.regulatory_elements)


def test_driven_routes_match_the_exported_tracks(crossing):
    _, expected, table, road, routes = crossing
    assert routes.matched.all() and routes.path.shape == (table.n_tracks, RouteConfig().n_points, 2)
    for k, track_id in enumerate(table.track_id):
        assert routes.track_lanelets(k) == expected[str(track_id)], track_id
    # on the centreline up to the chords of the scenario's turns and the 3 written decimals
    assert np.nanmax(routes.lateral) < 0.13
    stats = route_stats(routes, table)
    assert stats["matched_fraction"] == 1.0 and stats["lateral"]["median"] < 0.01
    # every route starts 40 m out and meets its stop line at the box edge, 32 m in
    np.testing.assert_allclose(routes.stop_arc, 32.0, atol=1e-3)


def test_lateral_distance_measures_an_offset_from_the_centreline(tmp_path):
    _export_routes(tmp_path, lateral=0.6)
    table, _ = read_scenario(tmp_path, SCENARIO)
    road = load_map(write_crossing_map(tmp_path / "map.osm"))
    stats = route_stats(match_routes(table, road), table)
    assert stats["matched_fraction"] == 1.0
    assert abs(stats["lateral"]["median"] - 0.6) < 0.01 and stats["lateral"]["p95"] < 0.6 + 0.13


def test_causal_route_uses_the_past_only(crossing):
    _, expected, table, road, routes = crossing
    for k, track_id in enumerate(table.track_id):
        rows = np.flatnonzero(table.track == k)
        chosen = [routes.candidate_sequence(int(c)) for c in routes.causal[rows]]
        lane = routes.causal_lanelet[rows]
        connector = expected[str(track_id)][1]
        # once on the connector the route is known; far out on the straight approach the least-turning is chosen
        on_connector = [seq for seq, ln in zip(chosen, lane) if ln == connector]
        assert len(on_connector) >= 3 and all(seq[:2] == expected[str(track_id)][1:] for seq in on_connector)
        far = [i for i in np.flatnonzero(np.hypot(table.x[rows], table.y[rows]) > 20.0)[:5]
               if lane[i] == expected[str(track_id)][0]]
        assert len(far) == 5 and all(chosen[i][1] % 1000 == 2 for i in far)
    # the choice at a row does not change when the rows after it are removed
    k = 1
    rows = np.flatnonzero(table.track == k)[:60]
    keep = np.ones(table.n_rows, bool)
    keep[np.flatnonzero(table.track == k)[60:]] = False
    cut = match_routes(table.select(keep), road)
    cut_rows = np.flatnonzero(table.select(keep).track == k)
    np.testing.assert_array_equal(cut.causal_lanelet[cut_rows], routes.causal_lanelet[rows])
    np.testing.assert_array_equal(cut.candidate_path[cut.causal[cut_rows]], routes.candidate_path[routes.causal[rows]])


def test_routes_meet_where_the_conflict_point_rows_see_them_meet():
    # The project's one "where do two paths meet" (resp_env.conflict_point.path_meeting) on the map's routes.
    table = route_table(IntersectionConfig())
    west_straight = resample_polyline(table[0, 0], 64)  # y = -2, heading +x from x = -30
    south_straight = resample_polyline(table[1, 0], 64)  # x = 2, heading +y from y = -30
    np.testing.assert_allclose(path_meeting(west_straight, south_straight), [32.0, 28.0], atol=1e-4)  # at (2, -2)
    west_right = resample_polyline(table[0, 2], 64)  # turns right onto x = -2, heading -y
    north_straight = resample_polyline(table[3, 0], 64)  # x = -2, heading -y from y = 30
    _, arc_b = path_meeting(west_right, north_straight)
    assert 37.5 < arc_b < 39.5  # where the turn joins the lane: y = -8.8, at the box edge (y = -8)
    assert path_meeting(west_straight, resample_polyline(table[2, 0], 64)) is None  # opposite lanes never meet


def test_cli_map_flag_default_lookup_and_stats_line(crossing, tmp_path, capsys):
    root = crossing[0]
    args = ["data", "interaction", "--root", str(root), "--scenario", SCENARIO, "--history", "5", "--horizon", "5",
            "--block-frames", "50"]
    assert main(args + ["--out", str(tmp_path / "default.npz")]) == 0
    out = capsys.readouterr().out
    assert f"map: {default_map_path(root, SCENARIO)} (20 lanelets" in out
    assert "routes: matched 100.0% of tracks; lateral distance to centerline median 0.00 m" in out
    meta = read_metadata(tmp_path / "default.npz")
    assert meta["format_version"] == 2 and meta["map"]["lanelets"] == 20 and meta["routes"]["path"] == "driven"
    scene_set = load_scene_set(tmp_path / "default.npz")
    paths, valid = scene_set.scene_paths(np.arange(3))
    assert paths.shape == (3, 6, 64, 2) and valid[:, 0].all()
    ego_track = scene_set.table.track[scene_set.scene_rows[:3, 0]]
    np.testing.assert_allclose(paths[:, 0], scene_set.routes.path[ego_track])
    assert main(["data", "stats", str(tmp_path / "default.npz"), "--activity-split", "none"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("routes:")]
    assert len(lines) == 1
    assert re.fullmatch(r"routes: matched \d+\.\d% of tracks; lateral distance to centerline median \d+\.\d\d m, "
                        r"p95 \d+\.\d\d m", lines[0])
    assert lines[0] == format_route_stats(route_stats(scene_set.routes, scene_set.table))
    stats = json.loads((tmp_path / "default_stats" / "stats.json").read_text())
    assert stats["routes"]["matched_fraction"] == 1.0

    other = write_crossing_map(tmp_path / "elsewhere" / "priority.osm", rule="right_of_way")
    assert main(args + ["--map", str(other), "--route", "causal", "--out", str(tmp_path / "flag.npz")]) == 0
    assert f"map: {other} (20 lanelets" in capsys.readouterr().out
    meta = read_metadata(tmp_path / "flag.npz")
    assert meta["map"]["path"] == str(other) and meta["routes"]["path"] == "causal"


def test_cli_without_a_map_says_so_in_one_line_and_bad_maps_fail(tmp_path, capsys):
    _export_routes(tmp_path, n_steps=40)
    args = ["data", "interaction", "--root", str(tmp_path), "--scenario", SCENARIO, "--history", "5",
            "--horizon", "5", "--block-frames", "20"]
    assert main(args + ["--out", str(tmp_path / "plain.npz")]) == 0
    out = capsys.readouterr().out
    map_lines = [ln for ln in out.splitlines() if ln.startswith("map:") or ln.startswith("routes:")]
    assert map_lines == [f"map: none (no --map and no {default_map_path(tmp_path, SCENARIO)}): scenes carry no lane "
                         "routes, everything else as without a map"]
    assert load_scene_set(tmp_path / "plain.npz").routes is None
    assert main(["data", "stats", str(tmp_path / "plain.npz"), "--activity-split", "none"]) == 0
    assert "routes: none (the cache was built without a map)" in capsys.readouterr().out
    missing = tmp_path / "missing.osm"
    assert main(args + ["--map", str(missing), "--out", str(tmp_path / "x.npz")]) == 2
    assert f"resp: error: {missing}: no such Lanelet2 map (.osm)" in capsys.readouterr().err
    not_a_map = tmp_path / "bad.osm"
    not_a_map.write_text("this is not xml")
    assert main(args + ["--map", str(not_a_map), "--out", str(tmp_path / "x.npz")]) == 2
    assert f"resp: error: {not_a_map}:" in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()


def test_version_1_caches_still_load(crossing, tmp_path):
    _, _, table, road, _ = crossing
    from training.data.interaction import ReadSummary
    from training.data.scenes import SceneConfig, build_scene_set
    from training.data.split import SplitConfig

    summary = ReadSummary()
    summary.files.append({"path": "x", "kind": "vehicle", "rows": table.n_rows, "kept": table.n_rows, "tracks": 1,
                          "sha256": ""})
    scene_set = build_scene_set(table, summary, SceneConfig(history=5, horizon=5), SplitConfig(block_frames=50))
    path = save_scene_set(scene_set, tmp_path / "v2.npz")
    with np.load(path) as data:
        arrays = dict(data)
    metadata = json.loads(str(arrays["metadata"]))
    metadata["format_version"] = 1
    arrays["metadata"] = np.asarray(json.dumps(metadata))
    np.savez(tmp_path / "v1.npz", **arrays)
    old = load_scene_set(tmp_path / "v1.npz")
    assert old.routes is None and old.n_scenes == scene_set.n_scenes
    metadata["format_version"] = 3
    arrays["metadata"] = np.asarray(json.dumps(metadata))
    np.savez(tmp_path / "v3.npz", **arrays)
    with pytest.raises(ValueError, match="format version 3, this resp reads 2"):
        load_scene_set(tmp_path / "v3.npz")
    with pytest.raises(MapError):
        bad = tmp_path / "empty.osm"
        bad.write_text('<?xml version="1.0"?>\n<osm version="0.6" generator="lanelet2">\n</osm>\n')
        load_map(bad)


@pytest.mark.slow
def test_routes_of_an_intersection_rollout_exported_in_the_interaction_layout(tmp_path):
    """The env's own closed loop (filter, linear feedback along the scenario's routes), exported as track files:
    every agent is matched to the fixture's lanelets of the route it was given. The env's route follower heads for
    the exit waypoint after a turn and so runs up to ~2.5 m beside the exit lane's centre for a while: the lateral
    distance is bounded on the median, not the tail."""
    import jax

    from resp_env.rollout import rollout_jit
    from scenarios.registry import make_scenario
    from training.data.export import export_trajectory

    scenario = make_scenario("intersection", max_agents=4, n_initial=4, arrival_process="none")
    params = scenario.default_params(horizon=150)
    _, trajectory = rollout_jit(jax.random.PRNGKey(0), params, scenario, None, 1, 150)
    export_trajectory(trajectory, tmp_path, SCENARIO, params.dt)
    table, _ = read_scenario(tmp_path, SCENARIO)
    routes = match_routes(table, load_map(write_crossing_map(tmp_path / "map.osm")))
    given = np.asarray(trajectory.route[0, 0])  # (slots, W, 2); track id = agent id + 1 = slot + 1 here
    reference = route_table(IntersectionConfig())
    assert routes.matched.all() and table.n_tracks == 4
    for k, track_id in enumerate(table.track_id):
        slot = int(track_id) - 1
        arm, kind = next((a, r) for a in range(4) for r in range(3)
                         if np.allclose(given[slot, 1:], reference[a, r, 1:], atol=1e-3))
        assert routes.track_lanelets(k) == _expected_lanelets(arm, ROUTES[kind])
    stats = route_stats(routes, table)
    assert stats["matched_fraction"] == 1.0 and stats["lateral"]["median"] < 0.3


@pytest.mark.skipif(not hasattr(__import__("resp_env.sample", fromlist=["SceneSample"]).SceneSample, "path"),
                    reason="SceneSample has no path field on this branch (the conflict-point branch adds it)")
def test_scene_samples_carry_the_paths_ahead_in_the_ego_frame(crossing):
    _, _, table, road, routes = crossing
    from training.data.interaction import ReadSummary
    from training.data.scenes import SceneConfig, build_scene_set
    from training.data.split import SplitConfig

    summary = ReadSummary()
    summary.files.append({"path": "x", "kind": "vehicle", "rows": table.n_rows, "kept": table.n_rows, "tracks": 1,
                          "sha256": ""})
    scene_set = dataclasses.replace(
        build_scene_set(table, summary, SceneConfig(history=5, horizon=5), SplitConfig(block_frames=50)),
        routes=routes)
    index = np.arange(0, scene_set.n_scenes, 97)
    sample = scene_set.samples(indices=index)
    assert sample.path.shape == (len(index), 6, 64, 2) and sample.path_mask[:, 0].all()
    # the ego's path starts 2 m of arc behind it (it drives on the centreline; on a turn of radius >= 6 m the chord
    # is at least 2 sin(1/6) 6 = 1.99 m) and runs on along its heading
    start = sample.path[:, 0, 0]
    assert (np.hypot(*start.T) > 1.98).all() and (np.hypot(*start.T) < 2.001).all() and (start[:, 0] < -1.6).all()
    assert (sample.path[:, 0, 1, 0] > sample.path[:, 0, 0, 0]).all()
    # back in the world frame every point lies on the track's driven route
    yaw, origin = sample.ego_yaw[:, None], sample.ego_origin[:, None]
    local = sample.path[:, 0]
    world = np.stack([np.cos(yaw) * local[..., 0] - np.sin(yaw) * local[..., 1],
                      np.sin(yaw) * local[..., 0] + np.cos(yaw) * local[..., 1]], -1) + origin
    tracks = scene_set.table.track[scene_set.scene_rows[index, 0]]
    from training.data.routes import project_polyline

    for points, track in zip(world, tracks):
        assert project_polyline(points, routes.path[track])[0].max() < 1e-3


def _osm_text(nodes: dict[int, tuple[float, float]], ways: dict[int, list[int]], lanelets: dict[int, dict]) -> str:
    """A hand-written OSM file (a fixture; only lanelet2 reads it): nodes at metric (x, y) -> lat/lon of the UTM
    projection at origin (0, 0), ways, and lanelet relations with ``{"left": [way ids], "right": [way ids]}``."""
    from lanelet2.core import BasicPoint3d
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    projector = UtmProjector(Origin(0.0, 0.0))
    lines = ['<?xml version="1.0"?>', '<osm version="0.6" generator="resp tests">']
    for node, (x, y) in nodes.items():
        gps = projector.reverse(BasicPoint3d(x, y, 0.0))
        lines.append(f'  <node id="{node}" version="1" lat="{gps.lat:.12f}" lon="{gps.lon:.12f}"/>')
    for way, refs in ways.items():
        lines += [f'  <way id="{way}" version="1">'] + [f'    <nd ref="{r}"/>' for r in refs]
        lines += ['    <tag k="type" v="line_thin"/>', "  </way>"]
    for lanelet, members in lanelets.items():
        lines.append(f'  <relation id="{lanelet}" version="1">')
        lines += [f'    <member type="way" ref="{w}" role="{role}"/>' for role in ("left", "right") for w in members[role]]
        lines += ['    <tag k="type" v="lanelet"/>', '    <tag k="subtype" v="road"/>', '    <tag k="one_way" v="yes"/>',
                  "  </relation>"]
    return "\n".join(lines + ["</osm>", ""])


def test_split_bounds_are_rebuilt_from_their_ways_and_unrepairable_lanelets_dropped(tmp_path):
    # Lanelet 1: right bound one way (y = 0), left bound split over ways 11 + 12 (y = 4); way 13 is a decoy that
    # leaves the left bound's middle node towards the lane's end but 3 m further out. Lanelet 2 (further along)
    # has both bounds split, its right ways listed against the driving direction: both are rebuilt from the ways
    # its relation lists. Lanelet 3 (beyond) lists left ways 5 m apart and a split right bound: dropped, and why.
    nodes = {1: (0, 0), 2: (10, 0), 3: (20, 0), 4: (0, 4), 5: (10, 4), 6: (20, 4), 7: (20, 7),
             8: (30, 0), 9: (40, 0), 10: (30, 4), 11: (40, 4),
             12: (50, 0), 13: (60, 0), 14: (45, 4), 15: (50, 4), 16: (55, 4), 17: (60, 4)}
    ways = {10: [1, 2, 3], 11: [4, 5], 12: [5, 6], 13: [5, 7], 20: [8, 9], 21: [3, 8], 22: [6, 10], 23: [10, 11],
            30: [9, 12], 31: [12, 13], 32: [11, 14], 33: [15, 16, 17]}
    lanelets = {1: {"left": [11, 12], "right": [10]}, 2: {"left": [22, 23], "right": [20, 21]},
                3: {"left": [32, 33], "right": [30, 31]}}
    path = tmp_path / "split.osm"
    path.write_text(_osm_text(nodes, ways, lanelets))
    road = load_map(path)
    assert road.repaired == [1, 2] and road.dropped == [3] and len(road.load_errors) == 5
    assert "do not join end to end (5.0 m apart)" in road.drop_reasons[3] and "3: both bounds broken" in road.describe()
    assert [p.id for p in road.lanelet(1).leftBound] == [4, 5, 6]
    assert [p.id for p in road.lanelet(2).leftBound] == [6, 10, 11] and [p.id for p in road.lanelet(2).rightBound] == [3, 8, 9]
    np.testing.assert_allclose(road.centerlines[1][[0, -1]], [[0, 2], [20, 2]], atol=1e-3)
    np.testing.assert_allclose(road.centerlines[2][[0, -1]], [[20, 2], [40, 2]], atol=1e-3)
    # the rebuilt bounds keep the file's nodes, so the routing graph connects the lanelets
    assert [int(ll.id) for ll in road.graph.following(road.lanelet(1))] == [2]
    assert road.summary()["drop_reasons"] == {"3": road.drop_reasons[3]}


def test_lanelets_across_a_gap_follow_each_other(tmp_path):
    # Lanelet 2 starts 0.5 m after lanelet 1 ends, on nodes of its own (non-adjacent bounds): lanelet2's graph
    # has no successor; the map adds one. Lanelet 3 starts 5 m sideways of lanelet 1's end: not a successor.
    nodes = {1: (0, 0), 2: (20, 0), 3: (0, 4), 4: (20, 4), 5: (20.5, 0), 6: (40, 0), 7: (20.5, 4), 8: (40, 4),
             9: (20, 5), 10: (40, 5), 11: (20, 9), 12: (40, 9)}
    ways = {10: [1, 2], 11: [3, 4], 20: [5, 6], 21: [7, 8], 30: [9, 10], 31: [11, 12]}
    lanelets = {1: {"left": [11], "right": [10]}, 2: {"left": [21], "right": [20]}, 3: {"left": [31], "right": [30]}}
    path = tmp_path / "gap.osm"
    path.write_text(_osm_text(nodes, ways, lanelets))
    road = load_map(path)
    assert list(road.graph.following(road.lanelet(1))) == [] and road.gap_successors == {1: [2]}
    assert "1 successors across gaps" in road.describe()


def test_pedestrians_get_no_lane_route(tmp_path):
    lane = route_table(IntersectionConfig())[0, 0]
    car, heading = _drive(lane, 60)
    walker, _ = _drive(lane, 60, start=5.0)  # along the same lane: it would match if lanes were for everyone
    walker[:, 2:] *= 0.3
    export_rollout(tmp_path, SCENARIO, np.stack([car, walker], 1), np.ones((60, 2), bool), [1, 2], np.full(2, 4.5),
                   np.full(2, 1.8), np.array([0, 1]), psi=np.stack([heading, heading], 1), decimals=3)
    table, _ = read_scenario(tmp_path, SCENARIO)
    routes = match_routes(table, load_map(write_crossing_map(tmp_path / "map.osm")))
    pedestrian = table.agent_type == 1
    assert routes.matched[~pedestrian].all() and not routes.matched[pedestrian].any()
    assert (routes.causal[pedestrian[table.track]] == -1).all()
    stats = route_stats(routes, table)
    assert stats["tracks"] == 1 and stats["matched_fraction"] == 1.0


def _with_defects(clean: Path, out: Path) -> Path:
    """The crossing map with the defects of maps the project has not seen: arm 0's left turn (1003) has both
    bounds split over two ways each, arm 3's incoming lanelet (4000) has its right bound written against the
    driving direction, and arm 1's exit (2001) starts on nodes of its own about 0.5 m on (non-adjacent bounds: no
    lanelet of the routing graph leads into it)."""
    import xml.etree.ElementTree as ElementTree

    tree = ElementTree.parse(clean)
    root = tree.getroot()
    ways = {int(w.get("id")): w for w in root.iter("way")}
    nodes = {int(n.get("id")): n for n in root.iter("node")}
    relations = {int(r.get("id")): r for r in root.iter("relation")}
    next_id = max(max(ways), max(nodes), max(relations)) + 1

    def bound(lanelet: int, role: str):
        return next(m for m in relations[lanelet].iter("member") if m.get("role") == role)

    for role in ("left", "right"):  # split: the second half of the way becomes a way of its own, listed after it
        member = bound(1003, role)
        way = ways[int(member.get("ref"))]
        refs = way.findall("nd")
        tail = ElementTree.SubElement(root, "way", {"id": str(next_id), "version": "1"})
        for nd in refs[len(refs) // 2:]:
            ElementTree.SubElement(tail, "nd", {"ref": nd.get("ref")})
        for tag in way.iter("tag"):
            ElementTree.SubElement(tail, "tag", dict(tag.attrib))
        for nd in refs[len(refs) // 2 + 1:]:
            way.remove(nd)
        members = list(relations[1003])
        relations[1003].insert(members.index(member) + 1,
                               ElementTree.Element("member", {"type": "way", "ref": str(next_id), "role": role}))
        next_id += 1
    way = ways[int(bound(4000, "right").get("ref"))]  # reversed
    refs = way.findall("nd")
    for nd in refs:
        way.remove(nd)
    for nd in refs[::-1]:
        way.insert(0, nd)
    for role in ("left", "right"):  # non-adjacent: a new first node 1.5% of the way along the (straight) bound
        way = ways[int(bound(2001, role).get("ref"))]
        first, second = (nodes[int(nd.get("ref"))] for nd in way.findall("nd")[:2])
        lat, lon = (float(first.get(k)) + 0.015 * (float(second.get(k)) - float(first.get(k))) for k in ("lat", "lon"))
        ElementTree.SubElement(root, "node", {"id": str(next_id), "version": "1", "lat": f"{lat:.12f}", "lon": f"{lon:.12f}"})
        way.find("nd").set("ref", str(next_id))
        next_id += 1
    tree.write(out)
    return out


def test_a_map_with_split_reversed_and_non_adjacent_bounds_still_matches_every_track(crossing, tmp_path):
    root, _, table, clean, _ = crossing
    road = load_map(_with_defects(default_map_path(root, SCENARIO), tmp_path / "defects.osm"))
    assert road.repaired == [1003] and road.dropped == [] and len(road.load_errors) == 2
    # every lanelet that led into arm 1's exit on the clean map leads into it across the gap
    assert sorted(a for a, bs in road.gap_successors.items() if 2001 in bs) == sorted(
        int(ll.id) for ll in clean.graph.previous(clean.lanelet(2001)))
    stats = route_stats(match_routes(table, road), table)
    assert stats["matched_fraction"] >= 0.95 and stats["lateral"]["p95"] <= 1.5 and not stats.get("unmatched")
