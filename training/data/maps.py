"""Lanelet2 road maps of recorded scenes: reading, repairing and summarising an INTERACTION ``.osm`` map.

The map is read by ``lanelet2`` (PyPI), never by hand: nodes are in lat/lon degrees near (0, 0) and the dataset's
devkit turns them into the track files' metric x/y with a UTM projection (WGS84, zone 31) minus the projection of
(0, 0); lanelet2's ``UtmProjector(Origin(0, 0))`` is exactly that (``docs/maps.md`` shows the check that recorded
positions land on the lanelets).

Repair (a documented choice, ``docs/maps.md``): lanelet2 requires one way per lanelet bound, while some INTERACTION
lanelets list a bound as several consecutive ways. ``loadRobust`` keeps such a lanelet with an empty bound and
reports the error. The bound is rebuilt from the map's own line strings: a chain of *orphan* ways (no lanelet
bounds them and no regulatory element names them any more: the dropped members) joined at shared end nodes, on
the correct side of the intact bound, with its ends closest to that bound's ends and its length closest to its
length, chosen jointly over the map's broken lanelets so that no way bounds two of them. A lanelet with both bounds
broken, or without such a chain, is dropped; ``RoadMap.repaired`` / ``dropped`` say which. Routing uses
lanelet2's German vehicle traffic rules (the only location lanelet2 ships; it reads the map's ``one_way`` and
``subtype`` tags, so walkways are not driveable).

Regulatory elements kept (``RoadMap.regulatory_elements``): every element's id, its attributes (``subtype``,
``sign_type`` of a speed limit, ...) and its lanelet2 roles
(``right_of_way``, ``yield``, ``ref_line``, ``refers``, ...) as ids; stop lines are the ``ref_line`` line strings
of right-of-way and all-way-stop elements plus every line string of type ``stop_line``.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path

import numpy as np

from resp_env.file_format import FileFormatError, check_readable

MAP_SUFFIX = ".osm"
PROJECTION = "utm(origin=(0, 0))"  # lanelet2.projection.UtmProjector(Origin(0, 0)): the INTERACTION devkit's
MAX_REPAIR_GAP = 10.0  # m: the rebuilt bound's ends lie at most this far from the opposite bound's ends
MAX_CHAIN = 4  # ways in one rebuilt bound
MAX_CANDIDATES = 6  # rebuilt bounds considered per lanelet
DROP_COST = 50.0  # m of score: a lanelet is dropped rather than given a bound this bad
NOT_A_BOUND = ("traffic_sign", "stop_line", "pedestrian_marking", "traffic_light")  # line string types


class MapError(FileFormatError):
    """A map file that lanelet2 cannot read into a usable road map (one line naming the file)."""


@dataclasses.dataclass(frozen=True)
class StopLine:
    """A stop line: its line string id and ``points (P, 2)`` (m, the track files' frame)."""

    id: int
    points: np.ndarray


@dataclasses.dataclass
class RoadMap:
    """A lanelet2 map with its routing graph.

    ``lanelet_map``: the lanelets that routing uses (repaired ones included, dropped ones not) as a
    ``lanelet2.core.LaneletMap``; ``graph``: its ``lanelet2.routing.RoutingGraph``; ``centerlines``: lanelet id ->
    ``(P, 2)`` centreline points (entry to exit); ``stop_lines``: id -> ``StopLine``; ``yield_stop``: lanelet id ->
    the stop line id a driver on that lanelet stops at (it yields there or it is an all-way stop);
    ``regulatory_elements``: JSON-able list of ``{"id", "subtype", roles...}``.
    """

    path: str
    sha256: str
    lanelet_map: object
    graph: object
    centerlines: dict[int, np.ndarray]
    stop_lines: dict[int, StopLine]
    yield_stop: dict[int, int]
    regulatory_elements: list[dict]
    repaired: list[int]
    dropped: list[int]
    load_errors: list[str]

    @property
    def lanelet_ids(self) -> list[int]:
        return sorted(self.centerlines)

    def lanelet(self, lanelet_id: int):
        return self.lanelet_map.laneletLayer[int(lanelet_id)]

    def summary(self) -> dict:
        """What the cache's metadata keeps about the map (``"map"`` entry)."""
        return {
            "path": self.path,
            "sha256": self.sha256,
            "projection": PROJECTION,
            "lanelets": len(self.centerlines),
            "repaired_lanelets": self.repaired,
            "dropped_lanelets": self.dropped,
            "regulatory_elements": self.regulatory_elements,
            "stop_lines": {str(k): v.points.round(3).tolist() for k, v in sorted(self.stop_lines.items())},
            "yield_stop": {str(k): v for k, v in sorted(self.yield_stop.items())},
        }


def _points(line) -> np.ndarray:
    return np.array([[p.x, p.y] for p in line], np.float64).reshape(-1, 2)


def _length(line: np.ndarray) -> float:
    return float(np.hypot(*np.diff(line, axis=0).T).sum())


def _side(bound: np.ndarray, points: np.ndarray) -> float:
    """Mean signed side (> 0: left) of ``points (P, 2)`` relative to the polyline ``bound (Q, 2)``'s direction."""
    direction = bound[-1] - bound[0]
    rel = points - bound[0]
    return float(np.mean(direction[0] * rel[:, 1] - direction[1] * rel[:, 0]))


def _orphan_ways(lanelet_map) -> list:
    """Line strings that no lanelet bounds and no regulatory element names: the members lanelet2 dropped from the
    lanelets whose bound it could not parse (every such member is one, on the INTERACTION maps)."""
    named = {int(ls.id) for ll in lanelet_map.laneletLayer for ls in (ll.leftBound, ll.rightBound)}
    for element in lanelet_map.regulatoryElementLayer:
        named.update(int(m.id) for members in element.parameters.values() for m in members)
    return [ls for ls in lanelet_map.lineStringLayer
            if int(ls.id) not in named and len(ls) >= 2
            and not ("type" in ls.attributes and ls.attributes["type"] in NOT_A_BOUND)]


def _bound_candidates(orphans: list, good, missing_left: bool) -> list[tuple[float, list[int], list]]:
    """Chains of orphan ways (joined at shared end nodes) that could replace a lanelet's broken bound: at least two
    ways, on the correct side of the good bound ``good``, ends within ``MAX_REPAIR_GAP`` of its ends. Each is
    ``(score, way ids, points)``, best first, at most ``MAX_CANDIDATES``; score (m) = the two end gaps plus the
    difference in length."""
    target = _points(good)
    target_length = _length(target)
    by_end: dict[int, list] = {}
    for line in orphans:
        by_end.setdefault(line[0].id, []).append((line, False))
        by_end.setdefault(line[-1].id, []).append((line, True))
    found = []
    for line in orphans:
        for reverse in (False, True):
            first = list(line)[::-1] if reverse else list(line)
            if np.hypot(first[0].x - target[0, 0], first[0].y - target[0, 1]) > MAX_REPAIR_GAP:
                continue
            stack = [([int(line.id)], first)]
            while stack:
                ids, pts = stack.pop()
                chain = np.array([[p.x, p.y] for p in pts])
                end_gap = float(np.hypot(*(chain[-1] - target[-1])))
                if len(ids) > 1 and end_gap <= MAX_REPAIR_GAP and (_side(target, chain) > 0) == missing_left:
                    score = float(np.hypot(*(chain[0] - target[0]))) + end_gap + abs(_length(chain) - target_length)
                    found.append((score, ids, pts))
                if len(ids) >= MAX_CHAIN:
                    continue
                for nxt, at_end in by_end.get(pts[-1].id, []):
                    if int(nxt.id) not in ids:  # reversed when the shared node is its last point
                        stack.append((ids + [int(nxt.id)], pts + (list(nxt)[::-1] if at_end else list(nxt))[1:]))
    found.sort(key=lambda f: (f[0], f[1]))
    return found[:MAX_CANDIDATES]


def _assign_bounds(options: list[list[tuple[float, list[int], list]]]) -> list[int]:
    """One candidate per broken lanelet (index into its options, -1: dropped, costing ``DROP_COST``) such that no
    way bounds two lanelets and the total score is least (exhaustive with pruning: a map has a handful)."""
    best = (np.inf, [])

    def search(k: int, used: frozenset, total: float, chosen: list[int]) -> None:
        nonlocal best
        if total >= best[0]:
            return
        if k == len(options):
            best = (total, chosen)
            return
        for index, (score, ids, _) in enumerate(options[k]):
            if used.isdisjoint(ids):
                search(k + 1, used | set(ids), total + score, chosen + [index])
        search(k + 1, used, total + DROP_COST, chosen + [-1])

    search(0, frozenset(), 0.0, [])
    return best[1]


def load_map(path: str | Path) -> RoadMap:
    """Read ``path`` (a Lanelet2 ``.osm`` map) with lanelet2; raises ``MapError`` / ``FileNotFoundError``."""
    path = check_readable(path, "Lanelet2 map (.osm)")
    try:
        import lanelet2
    except ImportError as err:
        raise MapError(f"{path}: reading a map needs the lanelet2 package (pip install lanelet2): {err}") from None
    from lanelet2.core import AllWayStop, LineString3d, RightOfWay, createMapFromLanelets, getId
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    raw = path.read_bytes()
    try:
        full_map, errors = lanelet2.io.loadRobust(str(path), UtmProjector(Origin(0.0, 0.0)))
    except Exception as err:  # lanelet2 raises its own C++ exception types (ParseError, ...)
        raise MapError(f"{path}: not a readable Lanelet2 map ({type(err).__name__}: {str(err).splitlines()[0][:200]})") from None
    errors = [e.strip() for e in errors if e.strip() and not e.startswith("Errors ocurred")]
    orphans = _orphan_ways(full_map)
    usable = [ll for ll in full_map.laneletLayer if len(ll.leftBound) >= 2 and len(ll.rightBound) >= 2]
    # One bound to rebuild, the other to measure it against; both broken: dropped.
    broken = [ll for ll in full_map.laneletLayer if (len(ll.leftBound) >= 2) != (len(ll.rightBound) >= 2)]
    dropped = [int(ll.id) for ll in full_map.laneletLayer if len(ll.leftBound) < 2 and len(ll.rightBound) < 2]
    options = [_bound_candidates(orphans, ll.leftBound if len(ll.leftBound) >= 2 else ll.rightBound,
                                 len(ll.leftBound) < 2) for ll in broken]
    repaired: list[int] = []
    for lanelet, choice, candidates in zip(broken, _assign_bounds(options), options):
        if choice < 0:
            dropped.append(int(lanelet.id))
            continue
        bound = LineString3d(getId(), candidates[choice][2])
        if len(lanelet.leftBound) < 2:
            lanelet.leftBound = bound
        else:
            lanelet.rightBound = bound
        repaired.append(int(lanelet.id))
        usable.append(lanelet)
    if not usable:
        detail = f" ({errors[0]})" if errors else ""
        raise MapError(f"{path}: no lanelets in this map{detail}")
    lanelet_map = createMapFromLanelets(usable)
    rules = lanelet2.traffic_rules.create(lanelet2.traffic_rules.Locations.Germany,
                                          lanelet2.traffic_rules.Participants.Vehicle)
    graph = lanelet2.routing.RoutingGraph(lanelet_map, rules)
    centerlines = {int(ll.id): _points(ll.centerline) for ll in lanelet_map.laneletLayer}

    stop_lines: dict[int, StopLine] = {}
    for line in full_map.lineStringLayer:
        if "type" in line.attributes and line.attributes["type"] == "stop_line":
            stop_lines[int(line.id)] = StopLine(int(line.id), _points(line))
    yield_stop: dict[int, int] = {}
    elements = []
    for element in full_map.regulatoryElementLayer:
        entry = {"id": int(element.id), "subtype": ""}
        entry.update({str(k): str(v) for k, v in dict(element.attributes).items() if k != "type"})  # e.g. sign_type
        for role, members in element.parameters.items():
            entry[str(role)] = [int(m.id) for m in members]
        elements.append(entry)
        pairs = []
        if isinstance(element, AllWayStop):
            pairs = list(zip(element.lanelets(), element.stopLines()))
        elif isinstance(element, RightOfWay) and element.stopLine is not None:
            pairs = [(ll, element.stopLine) for ll in element.yieldLanelets()]
        for lanelet, line in pairs:
            if line is None or len(line) < 2:
                continue
            stop_lines.setdefault(int(line.id), StopLine(int(line.id), _points(line)))
            yield_stop.setdefault(int(lanelet.id), int(line.id))
    return RoadMap(
        path=str(path), sha256=hashlib.sha256(raw).hexdigest(), lanelet_map=lanelet_map, graph=graph,
        centerlines=centerlines, stop_lines=stop_lines, yield_stop=yield_stop,
        regulatory_elements=sorted(elements, key=lambda e: e["id"]), repaired=sorted(repaired),
        dropped=sorted(dropped), load_errors=errors,
    )


def default_map_path(root: str | Path, scenario: str) -> Path:
    """The dataset's own layout: ``ROOT/maps/<scenario>.osm`` beside ``ROOT/recorded_trackfiles/``."""
    return Path(root) / "maps" / f"{scenario}{MAP_SUFFIX}"
