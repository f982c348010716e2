"""Lanelet2 road maps of recorded scenes: reading, repairing and summarising an INTERACTION ``.osm`` map.

The map is read by ``lanelet2`` (PyPI), never by hand: nodes are in lat/lon degrees near (0, 0) and the dataset's
devkit turns them into the track files' metric x/y with a UTM projection (WGS84, zone 31) minus the projection of
(0, 0); lanelet2's ``UtmProjector(Origin(0, 0))`` is exactly that (``docs/maps.md`` shows the check that recorded
positions land on the lanelets).

Repair (a documented choice, ``docs/maps.md``): lanelet2 requires one way per lanelet bound, while some INTERACTION
lanelets list a bound as several consecutive ways. ``loadRobust`` keeps such a lanelet with an empty bound and
reports the error. The bound is rebuilt from the ways the lanelet's own relation lists for it (the member list
lanelet2 discarded, read from the file with the standard library's XML parser: nothing else of the file is parsed
by hand), joined end to end at shared nodes (or ends within ``JOIN_TOLERANCE``) and oriented along the other bound,
so a lanelet with both bounds split is rebuilt too. Where the members do not join, the bound is searched among
the map's *orphan* ways (no lanelet bounds them and no regulatory element names them any more): a chain joined at
shared end nodes, on the correct side of the intact bound, with its ends closest to that bound's ends and its
length closest to its length, chosen jointly over those lanelets so that no way bounds two of them. A lanelet
that neither rebuilds is dropped; ``RoadMap.repaired`` / ``dropped`` say which and ``drop_reasons`` why.

Lanelets whose bounds do not share nodes where one ends and the next begins (non-adjacent bounds) are not
successors in lanelet2's routing graph. ``RoadMap.gap_successors`` adds them: lanelet b follows a when a's exit
(centreline end) lies within ``GAP_TOLERANCE`` of b's entry, their headings there differ by less than
``GAP_MAX_TURN``, a has no successor or b no predecessor in the graph (two connected lanes whose ends lie close
are a merge or a split, not a gap), and the graph has no successor path from a to b. Routing uses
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
JOIN_TOLERANCE = 0.5  # m: member ways of one bound join where their ends lie this close (or share a node)
GAP_TOLERANCE = 1.5  # m: a lanelet's exit this close to another's entry makes it a successor (non-adjacent bounds)
GAP_MAX_TURN = float(np.radians(30.0))  # rad: and their headings there differ by less than this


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
    ``regulatory_elements``: JSON-able list of ``{"id", "subtype", roles...}``; ``repaired`` / ``dropped``: the
    lanelets given a rebuilt bound / left out, ``drop_reasons`` why each was left out; ``gap_successors``: lanelet id
    -> the lanelets that follow it across a gap (module docstring), beside the routing graph's successors.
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
    drop_reasons: dict[int, str] = dataclasses.field(default_factory=dict)
    gap_successors: dict[int, list[int]] = dataclasses.field(default_factory=dict)

    @property
    def lanelet_ids(self) -> list[int]:
        return sorted(self.centerlines)

    def lanelet(self, lanelet_id: int):
        return self.lanelet_map.laneletLayer[int(lanelet_id)]

    def describe(self) -> str:
        """The build line's account of the lanelets: counts, then each dropped lanelet with its reason."""
        text = (f"{len(self.centerlines)} lanelets, {len(self.repaired)} with a rebuilt bound, {len(self.dropped)} "
                f"dropped")
        if self.dropped:
            text += " (" + "; ".join(f"{i}: {self.drop_reasons.get(i, 'unknown')}" for i in self.dropped) + ")"
        n_gaps = sum(len(v) for v in self.gap_successors.values())
        return text + (f", {n_gaps} successors across gaps" if n_gaps else "")

    def summary(self) -> dict:
        """What the cache's metadata keeps about the map (``"map"`` entry)."""
        return {
            "path": self.path,
            "sha256": self.sha256,
            "projection": PROJECTION,
            "lanelets": len(self.centerlines),
            "repaired_lanelets": self.repaired,
            "dropped_lanelets": self.dropped,
            "drop_reasons": {str(k): v for k, v in sorted(self.drop_reasons.items())},
            "gap_successors": {str(k): v for k, v in sorted(self.gap_successors.items())},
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


def _relation_members(raw: bytes) -> dict[int, dict[str, list[int]]]:
    """Lanelet relation id -> ``{"left": [way ids], "right": [way ids]}`` in the file's order: the member lists
    lanelet2 discards for a bound it cannot parse (module docstring). A file the XML parser cannot read gives {}."""
    import xml.etree.ElementTree as ElementTree

    try:
        root = ElementTree.fromstring(raw)
    except ElementTree.ParseError:
        return {}
    out: dict[int, dict[str, list[int]]] = {}
    for relation in root.iter("relation"):
        tags = {tag.get("k"): tag.get("v") for tag in relation.iter("tag")}
        if tags.get("type") != "lanelet":
            continue
        members: dict[str, list[int]] = {"left": [], "right": []}
        for member in relation.iter("member"):
            if member.get("type") == "way" and member.get("role") in members:
                members[member.get("role")].append(int(member.get("ref")))
        out[int(relation.get("id"))] = members
    return out


def _gap(p, q) -> float:
    return float(np.hypot(p.x - q.x, p.y - q.y))


def _join_ways(ways: list, ids: list[int]) -> tuple[list | None, str]:
    """The points of ``ways`` joined end to end in their listed order (each reversed where needed; ends join at a
    shared node or within ``JOIN_TOLERANCE``), or ``None`` and why not."""
    if not ways:
        return None, "its relation lists no way for it"
    chain = list(ways[0])
    for k, way in enumerate(ways[1:], 1):
        points = list(way)
        heads = [chain, chain[::-1]] if k == 1 else [chain]  # the first way's direction is known once two join
        options = [(c, q) for c in heads for q in (points, points[::-1])]
        joined = next(((c, q) for c, q in options if c[-1].id == q[0].id or _gap(c[-1], q[0]) <= JOIN_TOLERANCE), None)
        if joined is None:
            gap = min(_gap(c[-1], q[0]) for c, q in options)
            return None, f"its ways {', '.join(map(str, ids))} do not join end to end ({gap:.1f} m apart)"
        chain = joined[0] + joined[1][1:]
    if len(chain) < 2:
        return None, "its ways have fewer than two points"
    return chain, ""


def _oriented(chain: list, reference: np.ndarray) -> list:
    """``chain`` in the direction of the ``reference (P, 2)`` polyline (its start nearest the reference's start)."""
    pts = np.array([[p.x, p.y] for p in chain])
    forward = np.hypot(*(pts[0] - reference[0])) + np.hypot(*(pts[-1] - reference[-1]))
    backward = np.hypot(*(pts[-1] - reference[0])) + np.hypot(*(pts[0] - reference[-1]))
    return chain if forward <= backward else chain[::-1]


def _rebuild_from_members(lanelet, members: dict[str, list[int]], line_layer) -> tuple[dict[str, list] | None, str]:
    """The broken bound(s) of ``lanelet`` rebuilt from its relation's member ways: ``{"left"/"right": points}``,
    or ``None`` and why not."""
    intact = {side: bound for side, bound in (("left", lanelet.leftBound), ("right", lanelet.rightBound))
              if len(bound) >= 2}
    rebuilt: dict[str, list] = {}
    for side in ("right", "left"):
        if side in intact:
            continue
        ids = [w for w in members.get(side, []) if line_layer.exists(w)]
        chain, why = _join_ways([line_layer[w] for w in ids], ids)
        if chain is None:
            return None, f"{side} bound split and {why}"
        rebuilt[side] = chain
    right = _points(intact["right"]) if "right" in intact else None
    if "left" in rebuilt:  # orient the left bound along the right one (intact, or rebuilt in the file's order)
        reference = right if right is not None else np.array([[p.x, p.y] for p in rebuilt["right"]])
        rebuilt["left"] = _oriented(rebuilt["left"], reference)
    if "right" in rebuilt and "left" in intact:
        rebuilt["right"] = _oriented(rebuilt["right"], _points(intact["left"]))
    left = np.array([[p.x, p.y] for p in rebuilt["left"]]) if "left" in rebuilt else _points(intact["left"])
    right = np.array([[p.x, p.y] for p in rebuilt["right"]]) if "right" in rebuilt else right
    if _side(right, left) <= 0:
        if intact:
            return None, "its rebuilt bound lies on the wrong side of the intact one"
        rebuilt = {side: chain[::-1] for side, chain in rebuilt.items()}  # both rebuilt: the file ran against them
    return rebuilt, ""


def _gap_successors(centerlines: dict[int, np.ndarray], graph, lanelet_map) -> dict[int, list[int]]:
    """Lanelet id -> lanelets whose entry lies within ``GAP_TOLERANCE`` of its exit, headed within
    ``GAP_MAX_TURN`` of it, where one of the two is unconnected there and the routing graph does not reach the
    second from the first (module docstring)."""
    def heading(d):
        return np.arctan2(d[1], d[0])

    out: dict[int, list[int]] = {}
    ends = {i: (c[-1], heading(c[-1] - c[-2]), c[0], heading(c[1] - c[0])) for i, c in centerlines.items() if len(c) >= 2}
    for a, (exit_point, exit_heading, _, _) in ends.items():
        for b, (_, _, entry_point, entry_heading) in ends.items():
            turn = abs((exit_heading - entry_heading + np.pi) % (2 * np.pi) - np.pi)
            if a == b or np.hypot(*(exit_point - entry_point)) > GAP_TOLERANCE or turn > GAP_MAX_TURN:
                continue
            la, lb = lanelet_map.laneletLayer[a], lanelet_map.laneletLayer[b]
            if graph.following(la) and graph.previous(lb):  # both connected: lanes that meet at a merge or split
                continue
            if graph.shortestPath(la, lb, 0, False) is None:
                out.setdefault(a, []).append(b)
    return out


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
    members = _relation_members(raw)
    usable = [ll for ll in full_map.laneletLayer if len(ll.leftBound) >= 2 and len(ll.rightBound) >= 2]
    repaired: list[int] = []
    drop_reasons: dict[int, str] = {}
    used_ways: set[int] = set()
    search = []  # one bound broken, its members do not rebuild it: searched among the orphan ways below
    for lanelet in full_map.laneletLayer:
        if len(lanelet.leftBound) >= 2 and len(lanelet.rightBound) >= 2:
            continue
        rebuilt, why = _rebuild_from_members(lanelet, members.get(int(lanelet.id), {}), full_map.lineStringLayer)
        if rebuilt is None:
            if (len(lanelet.leftBound) >= 2) != (len(lanelet.rightBound) >= 2):
                search.append((lanelet, why))
            else:
                drop_reasons[int(lanelet.id)] = f"both bounds broken: {why}"
            continue
        for side, chain in rebuilt.items():
            bound = LineString3d(getId(), chain)
            if side == "left":
                lanelet.leftBound = bound
            else:
                lanelet.rightBound = bound
            used_ways.update(members[int(lanelet.id)][side])
        repaired.append(int(lanelet.id))
        usable.append(lanelet)
    orphans = [line for line in _orphan_ways(full_map) if int(line.id) not in used_ways]
    options = [_bound_candidates(orphans, ll.leftBound if len(ll.leftBound) >= 2 else ll.rightBound,
                                 len(ll.leftBound) < 2) for ll, _ in search]
    for (lanelet, why), choice, candidates in zip(search, _assign_bounds(options), options):
        if choice < 0:
            drop_reasons[int(lanelet.id)] = (f"{why}; no chain of unused ways fits it (ends within "
                                             f"{MAX_REPAIR_GAP:g} m of the other bound's, {len(candidates)} tried)")
            continue
        bound = LineString3d(getId(), candidates[choice][2])
        if len(lanelet.leftBound) < 2:
            lanelet.leftBound = bound
        else:
            lanelet.rightBound = bound
        repaired.append(int(lanelet.id))
        usable.append(lanelet)
    dropped = sorted(drop_reasons)
    if not usable:
        detail = f" ({errors[0]})" if errors else ""
        raise MapError(f"{path}: no lanelets in this map{detail}")
    lanelet_map = createMapFromLanelets(usable)
    rules = lanelet2.traffic_rules.create(lanelet2.traffic_rules.Locations.Germany,
                                          lanelet2.traffic_rules.Participants.Vehicle)
    graph = lanelet2.routing.RoutingGraph(lanelet_map, rules)
    centerlines = {int(ll.id): _points(ll.centerline) for ll in lanelet_map.laneletLayer}
    gap_successors = _gap_successors(centerlines, graph, lanelet_map)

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
        dropped=dropped, load_errors=errors, drop_reasons=drop_reasons, gap_successors=gap_successors,
    )


def default_map_path(root: str | Path, scenario: str) -> Path:
    """The dataset's own layout: ``ROOT/maps/<scenario>.osm`` beside ``ROOT/recorded_trackfiles/``."""
    return Path(root) / "maps" / f"{scenario}{MAP_SUFFIX}"
