"""The Lanelet2 map of the simulated 4-way crossing, written by lanelet2's own writer: the map of the synthetic
intersection datasets (``training.data.synthetic_intersection``) and the tests' map fixture.

The geometry is ``scenarios.intersection``'s (``IntersectionConfig`` defaults): roads along the axes, right-hand
traffic with lane centres ``lane_offset`` (2 m) right of the axis, lanes 4 m wide, conflict box
``|x|, |y| <= box_half`` (8 m). Per arm: an incoming lanelet from ``arm_length + 10`` m out to the box edge, an
outgoing one from the box edge out; in the box a straight, a left and a right lanelet per arm whose centrelines are
the scenario's routes (quarter circles of radius ``box_half + lane_offset`` / ``box_half - lane_offset``). Nodes are
shared where lanelets meet, so lanelet2's routing graph connects them. Every incoming lanelet ends at a stop line;
``rule="all_way_stop"`` puts them in one all-way stop, ``"right_of_way"`` gives the west-east road priority (north
and south yield at their stop lines).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ARMS = 4
LANE_HALF_WIDTH = 2.0
ARC_POINTS = 9
FIRST_FREE_ID = 10_000  # ids of points, line strings and rules start above the lanelets' fixed ids


def _rotation(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def _arc(centre: tuple[float, float], radius: float, start: float, stop: float) -> np.ndarray:
    angles = np.linspace(start, stop, ARC_POINTS)
    return np.stack([centre[0] + radius * np.cos(angles), centre[1] + radius * np.sin(angles)], -1)


def _arm0_lanes(box: float, offset: float, outer: float) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``(centre, left bound, right bound)`` of arm 0's lanelets (entering from the west, heading +x; ``out``: the
    exit lanelet of arm 0, heading -x). Turn bounds are exact arcs, so they meet the straight lanelets' nodes."""
    w = LANE_HALF_WIDTH

    def straight(a, b):
        a, b = np.asarray(a, float), np.asarray(b, float)
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([-d[1], d[0]])
        centre = np.stack([a, b])
        return centre, centre + w * n, centre - w * n

    r_right, r_left = box - offset, box + offset
    return {
        "in": straight((-outer, -offset), (-box, -offset)),
        "out": straight((-box, offset), (-outer, offset)),
        "straight": straight((-box, -offset), (box, -offset)),
        # clockwise about (-box, -box): the left bound is the outer arc
        "right": tuple(_arc((-box, -box), r, np.pi / 2, 0.0) for r in (r_right, r_right + w, r_right - w)),
        # counter-clockwise about (-box, box): the left bound is the inner arc
        "left": tuple(_arc((-box, box), r, -np.pi / 2, 0.0) for r in (r_left, r_left - w, r_left + w)),
    }


def write_crossing_map(path: str | Path, box_half: float = 8.0, lane_offset: float = 2.0, arm_length: float = 30.0,
                       rule: str = "all_way_stop") -> Path:
    """Write the crossing (module docstring) to ``path`` (``.osm``, lat/lon of the UTM projection at origin (0, 0),
    like the INTERACTION maps); returns the path. Lanelet ids: ``1000 * (arm + 1) + k`` for k = 0 in, 1 out,
    2 straight, 3 left, 4 right."""
    import lanelet2
    from lanelet2.core import (AllWayStop, AttributeMap, Lanelet, LaneletMap, LaneletWithStopLine, LineString3d,
                               Point3d, RightOfWay, getId, registerId)
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    if rule not in ("all_way_stop", "right_of_way"):
        raise ValueError(f"unknown rule {rule!r}")
    registerId(FIRST_FREE_ID)  # getId() then never returns a fixed lanelet id
    points: dict[tuple[float, float], Point3d] = {}

    def point(xy) -> Point3d:
        key = (round(float(xy[0]), 6), round(float(xy[1]), 6))
        if key not in points:
            points[key] = Point3d(getId(), key[0], key[1], 0.0)
        return points[key]

    def line(xy: np.ndarray, kind: str) -> LineString3d:
        return LineString3d(getId(), [point(p) for p in xy], AttributeMap({"type": kind}))

    attributes = {"type": "lanelet", "subtype": "road", "location": "urban", "one_way": "yes"}
    lanelet_map = LaneletMap()
    incoming, stops = [], []
    names = ("in", "out", "straight", "left", "right")
    for arm in range(ARMS):
        rotation = _rotation(arm * np.pi / 2)
        for k, name in enumerate(names):
            _, left, right = (xy @ rotation.T for xy in _arm0_lanes(box_half, lane_offset, arm_length + 10.0)[name])
            lanelet = Lanelet(1000 * (arm + 1) + k, line(left, "line_thin"), line(right, "line_thin"),
                              AttributeMap(attributes))
            lanelet_map.add(lanelet)
            if name == "in":
                stop = line(np.stack([left[-1], right[-1]]), "stop_line")
                incoming.append(lanelet)
                stops.append(stop)
    element = {"type": "regulatory_element", "subtype": rule}
    if rule == "all_way_stop":
        regulatory = AllWayStop(getId(), AttributeMap(element),
                                [LaneletWithStopLine(ll, stop) for ll, stop in zip(incoming, stops)], [])
        lanelet_map.add(regulatory)
        for ll in incoming:
            ll.addRegulatoryElement(regulatory)
    else:  # west (arm 0) and east (arm 2) have priority; south (1) and north (3) yield at their stop lines
        for arm in (1, 3):
            regulatory = RightOfWay(getId(), AttributeMap(element), [incoming[0], incoming[2]], [incoming[arm]],
                                    stops[arm])
            lanelet_map.add(regulatory)
            for ll in (incoming[0], incoming[2], incoming[arm]):
                ll.addRegulatoryElement(regulatory)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lanelet2.io.write(str(path), lanelet_map, UtmProjector(Origin(0.0, 0.0)))
    return path
