"""Routes of recorded tracks on a lanelet2 map: the lanelet sequence each track drove, its centreline as the
agent's path, a causal choice of route from a history alone, stop lines on a path and conflict points of two paths.

Matching (``match_routes``; ``docs/maps.md``). A row's candidate lanelets are those lanelet2 finds within
``RouteConfig.candidate_distance`` of its position (``lanelet2.geometry.findWithin2d``; 0 inside the lanelet)
whose centreline direction at the row's projection is within ``heading_tolerance`` of its heading ``psi``.
Cost of a row on a lanelet: ``(d / lateral_scale)^2 + (dpsi / heading_scale)^2`` (d: distance to the
centreline). Moving from lanelet a to b costs 0 if a == b, ``hop_cost`` per successor step when the routing graph
reaches b from a without a lane change (``RoutingGraph.shortestPath``), plus ``lane_change_cost`` for one change
to a left or right neighbour before or after those successors (routable or not: drivers turn into the
neighbouring lane of the one the map connects), and is impossible otherwise.

- **Driven route** (what the track drove; analysis and counterfactual replays): the least-cost sequence over the
  track's rows every ``stride`` frames (Viterbi over all lanelets; a row off the chosen lanelet costs
  ``off_lane_cost``, so a driver cutting a corner across another lane stays on its route), with the lanelets
  between two matched ones filled in from the routing graph. A track is *matched* when such a sequence exists
  and at least ``min_coverage`` of those rows lie on the lanelet it gives them. Its path is the concatenated
  centrelines from the first lanelet's entry to the last one's exit (cut where a lane change crosses over),
  resampled by arc length to ``n_points`` points ``(W, 2)``.
- **Causal route** (prediction from a history alone): at every row, the lanelet the track is on given its rows up
  to then (the forward pass of the same costs: the past only), then the route from that lanelet to a map exit
  (``RoutingGraph.possiblePaths``, no lane changes) nearest to the row's constant-speed, constant-yaw-rate
  extrapolation over ``causal_lookahead`` seconds at no less than ``causal_min_speed`` (so a waiting car's heading
  still points at its route): the most likely successor given position and heading; ties (no turn yet) go to the
  route that turns least.

Shapes: ``R`` rows of the ``TrackTable``, ``K`` tracks, ``W`` path points, ``P`` candidate routes.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from resp_env.sample import AGENT_TYPE_VEHICLE
from training.data.interaction import FRAME_MS, TrackTable
from training.data.maps import RoadMap
from training.progress import progress_bar

ROUTE_CHOICES = ("driven", "causal")
# Why a track has no driven route (``TrackRoutes.unmatched_reason``): not a vehicle (lanes are for vehicles); fewer
# than ``min_coverage`` of its sampled rows have a lanelet within ``candidate_distance`` heading its way (off the
# map, or where the map's lanelets are missing); no lanelet sequence of the routing graph links its rows (a missing
# successor); a sequence exists but leaves too many of its rows off their lanelets.
UNMATCHED_REASONS = ("matched", "not_a_vehicle", "no_lane_nearby", "no_route", "off_lane")


@dataclasses.dataclass(frozen=True)
class RouteConfig:
    """Matching parameters (kept in the cache metadata); see the module docstring."""

    n_points: int = 64
    candidate_distance: float = 1.0
    heading_tolerance: float = float(np.pi / 2)
    lateral_scale: float = 1.0
    heading_scale: float = 0.3
    hop_cost: float = 0.5
    lane_change_cost: float = 4.0
    off_lane_cost: float = 16.0
    stride: int = 5
    min_coverage: float = 0.6
    causal_lookahead: tuple[float, ...] = (1.0, 2.0, 3.0)
    yaw_rate_window: int = 3
    causal_min_speed: float = 5.0

    def __post_init__(self) -> None:
        if self.n_points < 2 or self.stride < 1 or not 0 < self.min_coverage <= 1:
            raise ValueError(f"n_points >= 2, stride >= 1 and 0 < min_coverage <= 1 required: {self}")


def resample_polyline(points: np.ndarray, n_points: int) -> np.ndarray:
    """``points (P, 2)`` -> ``(n_points, 2)`` equally spaced by arc length (first and last point kept)."""
    points = np.asarray(points, np.float64)
    seg = np.hypot(*np.diff(points, axis=0).T)
    keep = np.r_[True, seg > 1e-9]
    points, arc = points[keep], np.r_[0.0, np.cumsum(seg[seg > 1e-9])]
    if len(points) == 1:
        return np.repeat(points, n_points, axis=0)
    s = np.linspace(0.0, arc[-1], n_points)
    return np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], -1)


def paths_ahead(paths: np.ndarray, positions: np.ndarray, behind: float = 2.0) -> np.ndarray:
    """Each path from ``behind`` m before the agent's projection on it to its end, resampled to the same number of
    points: ``paths (M, W, 2)``, ``positions (M, 2)`` -> ``(M, W, 2)`` (a path shorter than that stays whole)."""
    paths = np.asarray(paths, np.float64)
    m, w, _ = paths.shape
    if m == 0:
        return paths.copy()
    a, ab = paths[:, :-1], np.diff(paths, axis=1)
    length2 = (ab ** 2).sum(-1)
    rel = np.asarray(positions, np.float64)[:, None] - a
    t = np.clip((rel * ab).sum(-1) / np.maximum(length2, 1e-12), 0.0, 1.0)
    dist = np.hypot(*(rel - t[..., None] * ab).transpose(2, 0, 1))
    k = np.argmin(dist, axis=1)
    seg = np.sqrt(length2)
    arc = np.concatenate([np.zeros((m, 1)), np.cumsum(seg, axis=1)], axis=1)  # (M, W), non-decreasing per row
    rows = np.arange(m)
    start = np.maximum(arc[rows, k] + t[rows, k] * seg[rows, k] - behind, 0.0)
    target = start[:, None] + (arc[:, -1] - start)[:, None] * np.linspace(0.0, 1.0, w)[None]
    # one searchsorted over all rows: each row's arcs shifted past the previous row's
    shift = (rows * (arc[:, -1].max() + 1.0))[:, None]
    index = np.searchsorted((arc + shift).ravel(), (target + shift).ravel(), side="right").reshape(m, w) - 1
    index = np.clip(index - rows[:, None] * w, 0, w - 2)
    seg_len = np.take_along_axis(seg, index, axis=1)
    frac = np.clip((target - np.take_along_axis(arc, index, axis=1)) / np.maximum(seg_len, 1e-12), 0.0, 1.0)
    base = np.take_along_axis(paths, index[..., None], axis=1)
    step = np.take_along_axis(ab, index[..., None], axis=1)
    return base + frac[..., None] * step


def project_polyline(points: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest point of the polyline ``line (P, 2)`` to each of ``points (M, 2)``: ``distance (M,)`` (m),
    ``arc (M,)`` (arc length of the nearest point) and ``direction (M,)`` (heading of that segment, rad)."""
    points = np.asarray(points, np.float64).reshape(-1, 2)
    line = np.asarray(line, np.float64)
    a, b = line[:-1], line[1:]
    ab = b - a
    length2 = np.maximum((ab ** 2).sum(-1), 1e-12)
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / length2[None], 0.0, 1.0)  # (M, S)
    nearest = a[None] + t[..., None] * ab[None]
    dist = np.hypot(*(points[:, None] - nearest).transpose(2, 0, 1))
    k = np.argmin(dist, axis=1)
    arc0 = np.r_[0.0, np.cumsum(np.sqrt(length2))]
    rows = np.arange(len(points))
    return dist[rows, k], arc0[k] + t[rows, k] * np.sqrt(length2[k]), np.arctan2(ab[k, 1], ab[k, 0])


def _wrap(angle):
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def polyline_crossings(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Crossings of polylines ``a (P, 2)`` and ``b (Q, 2)``: ``(C, 4)`` rows ``[x, y, arc_a, arc_b]``, by arc_a."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    p, r = a[:-1], np.diff(a, axis=0)
    q, s = b[:-1], np.diff(b, axis=0)
    cross = r[:, None, 0] * s[None, :, 1] - r[:, None, 1] * s[None, :, 0]
    qp = q[None] - p[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * s[None, :, 1] - qp[..., 1] * s[None, :, 0]) / cross
        u = (qp[..., 0] * r[:, None, 1] - qp[..., 1] * r[:, None, 0]) / cross
    hit = (np.abs(cross) > 1e-12) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    i, j = np.nonzero(hit)
    arc_a = np.r_[0.0, np.cumsum(np.hypot(*r.T))]
    arc_b = np.r_[0.0, np.cumsum(np.hypot(*s.T))]
    points = p[i] + t[i, j, None] * r[i]
    out = np.column_stack([points, arc_a[i] + t[i, j] * np.hypot(*r[i].T), arc_b[j] + u[i, j] * np.hypot(*s[j].T)])
    return out[np.argsort(out[:, 2])] if len(out) else out.reshape(0, 4)


@dataclasses.dataclass(frozen=True)
class TrackRoutes:
    """Routes of every track of a ``TrackTable`` (stored in the scene cache as ``routes.<field>``).

    Per track ``(K,)``: ``matched`` (bool), ``path (K, W, 2)`` (driven route's centreline, NaN if unmatched),
    ``path_length`` (m), ``stop_arc`` (arc length along the path of the first stop line it meets, NaN if none),
    ``lanelet_offsets (K + 1,)`` into ``lanelets (L,)`` (lanelet ids of the driven route in order). Per row ``(R,)``:
    ``lateral`` (distance of the row to its track's path, NaN if unmatched), ``causal`` (index into the candidate
    routes, -1 where the row has no candidate lanelet), ``causal_lanelet`` (the lanelet the causal pass puts the row
    on, -1 none). Candidate routes ``(P, ...)``: ``candidate_path (P, W, 2)``, ``candidate_stop_arc (P,)``,
    ``candidate_offsets (P + 1,)`` into ``candidate_lanelets``. ``unmatched_reason (K,)``: index into
    ``UNMATCHED_REASONS`` of why a track has no driven route (0 for matched tracks; ``None`` in caches written
    before it existed).
    """

    matched: np.ndarray
    path: np.ndarray
    path_length: np.ndarray
    stop_arc: np.ndarray
    lanelets: np.ndarray
    lanelet_offsets: np.ndarray
    lateral: np.ndarray
    causal: np.ndarray
    causal_lanelet: np.ndarray
    candidate_path: np.ndarray
    candidate_stop_arc: np.ndarray
    candidate_lanelets: np.ndarray
    candidate_offsets: np.ndarray
    unmatched_reason: np.ndarray | None = None

    PREFIX = "routes."

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {self.PREFIX + f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if getattr(self, f.name) is not None}

    @classmethod
    def from_arrays(cls, arrays) -> "TrackRoutes":
        present = {f.name: np.asarray(arrays[cls.PREFIX + f.name]) for f in dataclasses.fields(cls)
                   if cls.PREFIX + f.name in arrays}
        return cls(**present)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(cls.PREFIX + f.name for f in dataclasses.fields(cls))

    def check_shapes(self, table: TrackTable) -> None:
        """``ValueError`` unless the arrays fit ``table`` (K tracks, R rows) and each other."""
        k, r = table.n_tracks, table.n_rows
        w = self.path.shape[1] if self.path.ndim == 3 else -1
        expected = {"matched": (k,), "path": (k, w, 2), "path_length": (k,), "stop_arc": (k,),
                    "lanelet_offsets": (k + 1,), "lateral": (r,), "causal": (r,), "causal_lanelet": (r,),
                    "candidate_path": (self.candidate_stop_arc.shape[0], w, 2),
                    "candidate_offsets": (self.candidate_stop_arc.shape[0] + 1,)}
        if self.unmatched_reason is not None:
            expected["unmatched_reason"] = (k,)
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"routes.{name} has shape {getattr(self, name).shape}, expected {shape}")
        if (self.causal >= self.candidate_stop_arc.shape[0]).any():
            raise ValueError("routes.causal indexes past routes.candidate_path")

    def track_lanelets(self, track: int) -> list[int]:
        return self.lanelets[self.lanelet_offsets[track]:self.lanelet_offsets[track + 1]].tolist()

    def candidate_sequence(self, index: int) -> list[int]:
        return self.candidate_lanelets[self.candidate_offsets[index]:self.candidate_offsets[index + 1]].tolist()

    def row_paths(self, rows: np.ndarray, table: TrackTable, choice: str = "driven") -> tuple[np.ndarray, np.ndarray]:
        """The path of each row's agent: ``(..., W, 2)`` and a validity mask ``(...)`` for ``rows (...)`` (-1: none).
        ``"driven"``: its track's driven route; ``"causal"``: the row's causal route."""
        if choice not in ROUTE_CHOICES:
            raise ValueError(f"unknown route choice {choice!r}; choose one of {', '.join(ROUTE_CHOICES)}")
        rows = np.asarray(rows)
        safe = np.maximum(rows, 0)
        if choice == "driven":
            track = table.track[safe]
            valid = (rows >= 0) & self.matched[track]
            paths = self.path[track]
        else:
            index = self.causal[safe]
            valid = (rows >= 0) & (index >= 0)
            paths = self.candidate_path[np.maximum(index, 0)]
        return np.where(valid[..., None, None], paths, 0.0).astype(np.float32), valid


class _Lanes:
    """Per-lanelet geometry and the transition costs between lanelets (dense over the map's ``n`` lanelets).

    ``expansion[(a, b)]``: the lanelets driven from a to b, b included, each with whether it is entered by a lane
    change: successors (no lane change), or one lane change to a neighbour (left/right, routable or not) before or
    after them (a driver may turn into the neighbouring lane of the one the map connects)."""

    def __init__(self, road: RoadMap, config: RouteConfig):
        import lanelet2

        self.road, self.config = road, config
        self.ids = np.asarray(road.lanelet_ids, np.int64)
        self.index = {int(i): k for k, i in enumerate(self.ids)}
        self.centerlines = [road.centerlines[int(i)] for i in self.ids]
        n = len(self.ids)
        graph = road.graph
        lanelets = [road.lanelet(int(i)) for i in self.ids]
        follow = np.full((n, n), np.inf)
        follow_via: dict[tuple[int, int], list[int]] = {}
        neighbours = np.zeros((n, n), bool)
        for a, la in enumerate(lanelets):
            follow[a, a] = 0.0
            for b, lb in enumerate(lanelets):
                if a != b and (path := graph.shortestPath(la, lb, 0, False)) is not None:
                    ids = [self.index[int(ll.id)] for ll in path]
                    follow[a, b] = config.hop_cost * (len(ids) - 1)
                    follow_via[(a, b)] = ids[1:]
            for side in (graph.left(la), graph.right(la), graph.adjacentLeft(la), graph.adjacentRight(la)):
                if side is not None and int(side.id) in self.index:
                    neighbours[a, self.index[int(side.id)]] = True
        self._add_gap_successors(road, config, follow, follow_via)
        self.transition = follow.copy()
        self.expansion: dict[tuple[int, int], list[tuple[int, bool]]] = {
            key: [(i, False) for i in via] for key, via in follow_via.items()}
        change = np.where(neighbours, config.lane_change_cost, np.inf)
        for a in range(n):
            for b in range(n):
                if np.isfinite(self.transition[a, b]):
                    continue
                # successors then a lane change (c ~ b), or a lane change (a ~ c) then successors
                after = follow[a] + change[:, b]
                before = change[a] + follow[:, b]
                c_after, c_before = int(np.argmin(after)), int(np.argmin(before))
                if min(after[c_after], before[c_before]) == np.inf:
                    continue
                if after[c_after] <= before[c_before]:
                    self.transition[a, b] = after[c_after]
                    head = [(i, False) for i in follow_via.get((a, c_after), [])]
                    self.expansion[(a, b)] = head + [(b, True)]
                else:
                    self.transition[a, b] = before[c_before]
                    tail = [(i, False) for i in follow_via.get((c_before, b), [])]
                    self.expansion[(a, b)] = [(c_before, True)] + tail
        self._lanelet_layer = road.lanelet_map.laneletLayer
        self._point = lanelet2.core.BasicPoint2d
        self._find = lanelet2.geometry.findWithin2d

    def _add_gap_successors(self, road: RoadMap, config: RouteConfig, follow: np.ndarray,
                            follow_via: dict[tuple[int, int], list[int]]) -> None:
        """Successor steps across the map's gaps (``RoadMap.gap_successors``: bounds that do not share nodes), and
        the successor paths through them, for the pairs the routing graph does not connect (its own paths stay)."""
        gaps = [(self.index[a], self.index[b]) for a, bs in road.gap_successors.items() for b in bs
                if a in self.index and b in self.index]
        if not gaps:
            return
        unreached = ~np.isfinite(follow)
        for a, b in gaps:
            follow[a, b] = config.hop_cost
            follow_via[(a, b)] = [b]
        for k in range(len(self.ids)):  # Floyd-Warshall over the pairs nothing connected before
            through = follow[:, k, None] + follow[None, k, :]
            for a, b in zip(*np.nonzero(unreached & (through < follow))):
                follow[a, b] = through[a, b]
                follow_via[(a, b)] = follow_via[(a, k)] + follow_via[(k, b)]

    def candidates(self, x: np.ndarray, y: np.ndarray, psi: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per point: candidate lanelet indices ``(C,)`` and their costs ``(C,)``."""
        cfg = self.config
        near = [[self.index[int(ll.id)] for _, ll in self._find(self._lanelet_layer, self._point(float(px), float(py)),
                                                                    cfg.candidate_distance)
                 if int(ll.id) in self.index] for px, py in zip(x, y)]
        out = [(np.zeros(0, np.int64), np.zeros(0)) for _ in near]
        by_lane: dict[int, list[int]] = {}
        for m, lanes in enumerate(near):
            for lane in lanes:
                by_lane.setdefault(lane, []).append(m)
        pieces: list[list[tuple[int, float]]] = [[] for _ in near]
        for lane, members in by_lane.items():
            members = np.asarray(members)
            dist, _, direction = project_polyline(np.stack([x[members], y[members]], -1), self.centerlines[lane])
            dpsi = np.abs(_wrap(psi[members] - direction))
            cost = (dist / cfg.lateral_scale) ** 2 + (dpsi / cfg.heading_scale) ** 2
            for m, ok, c in zip(members, dpsi <= cfg.heading_tolerance, cost):
                if ok:
                    pieces[m].append((lane, float(c)))
        for m, piece in enumerate(pieces):
            if piece:
                piece.sort()
                out[m] = (np.asarray([p[0] for p in piece], np.int64), np.asarray([p[1] for p in piece]))
        return out


def _emissions(cands: list[tuple[np.ndarray, np.ndarray]], n_lanes: int, off_lane_cost: float) -> np.ndarray:
    """Cost of each point on each lanelet ``(M, n)``: its candidate cost, ``off_lane_cost`` where the lanelet is not
    a candidate (the point is then explained as an outlier: a driver cutting a corner across another lane)."""
    out = np.full((len(cands), n_lanes), off_lane_cost)
    for m, (lanes, cost) in enumerate(cands):
        out[m, lanes] = cost
    return out


def _viterbi(emission: np.ndarray, transition: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-cost lanelet per point ``(M,)`` for ``emission (M, n)`` and ``transition (n, n)``; and its cost."""
    cost = emission[0].copy()
    back = np.zeros(emission.shape, np.int64)
    for m in range(1, len(emission)):
        total = cost[:, None] + transition
        back[m] = np.argmin(total, axis=0)
        cost = total[back[m], np.arange(total.shape[1])] + emission[m]
    choice = np.zeros(len(emission), np.int64)
    choice[-1] = int(np.argmin(cost))
    for m in range(len(emission) - 1, 0, -1):
        choice[m - 1] = back[m, choice[m]]
    return choice, float(cost[choice[-1]])


def _forward_lanelets(emission: np.ndarray, transition: np.ndarray) -> np.ndarray:
    """Causal filtering: at each point the end lanelet of the least-cost sequence over the points up to it."""
    out = np.zeros(len(emission), np.int64)
    cost = emission[0].copy()
    out[0] = int(np.argmin(cost))
    for m in range(1, len(emission)):
        cost = (cost[:, None] + transition).min(axis=0) + emission[m]
        cost -= cost.min()  # keeps the numbers small over long tracks; the argmin is unchanged
        out[m] = int(np.argmin(cost))
    return out


def _sequence_polyline(lanes: _Lanes, sequence: list[int], cuts: dict[int, tuple[float, float]]) -> np.ndarray:
    """Concatenated centrelines of lanelet indices ``sequence``; ``cuts[k] = (end arc of k, start arc of k + 1)``
    at a lane change between items k and k + 1."""
    parts = []
    for k, lane in enumerate(sequence):
        line = lanes.centerlines[lane]
        arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(line, axis=0).T))]
        lo = cuts[k - 1][1] if (k - 1) in cuts else 0.0
        hi = cuts[k][0] if k in cuts else arc[-1]
        inside = (arc > lo) & (arc < hi)
        start = np.array([np.interp(lo, arc, line[:, 0]), np.interp(lo, arc, line[:, 1])])
        stop = np.array([np.interp(hi, arc, line[:, 0]), np.interp(hi, arc, line[:, 1])])
        parts.append(np.vstack([start, line[inside], stop]))
    return np.vstack(parts)


def _stop_arc(road: RoadMap, lane_ids: list[int], path: np.ndarray) -> float:
    """Arc length along ``path`` of the first stop line of its lanelets (NaN if none): the crossing with the line,
    else the projection of the line's midpoint."""
    for lane_id in lane_ids:
        stop = road.yield_stop.get(int(lane_id))
        if stop is None:
            continue
        line = road.stop_lines[stop].points
        crossings = polyline_crossings(path, line)
        if crossings.size:
            return float(crossings[0, 2])
        return float(project_polyline(line.mean(axis=0, keepdims=True), path)[1][0])
    return float("nan")


def _candidate_routes(lanes: _Lanes, config: RouteConfig):
    """Every route from each lanelet to an exit (``RoutingGraph.possiblePaths``, no lane changes): per start lanelet
    index the candidate indices, and the candidates' lanelet index sequences, paths ``(P, W, 2)``, total turn."""
    import lanelet2

    road = lanes.road
    params = lanelet2.routing.PossiblePathsParams(1e9, None, 0, False, True)  # to every dead end (exit)
    by_start, sequences, paths, turns = [], [], [], []
    for lane_id in lanes.ids:
        start = []
        for path in road.graph.possiblePaths(road.lanelet(int(lane_id)), params):
            seq = [lanes.index[int(ll.id)] for ll in path]
            line = _sequence_polyline(lanes, seq, {})
            heading = np.unwrap(np.arctan2(*np.diff(resample_polyline(line, config.n_points), axis=0).T[::-1]))
            start.append(len(sequences))
            sequences.append(seq)
            paths.append(resample_polyline(line, config.n_points))
            turns.append(abs(float(heading[-1] - heading[0])))
        by_start.append(np.asarray(start, np.int64))
    return by_start, sequences, np.asarray(paths, np.float64).reshape(-1, config.n_points, 2), np.asarray(turns)


def _extrapolate(x, y, vx, vy, psi, yaw_rate, times) -> np.ndarray:
    """Constant speed and yaw rate from each row: ``(M, len(times), 2)``."""
    speed = np.hypot(vx, vy)[:, None]
    t = np.asarray(times)[None]
    w = yaw_rate[:, None]
    small = np.abs(w) < 1e-3
    w_safe = np.where(small, 1.0, w)
    dx = np.where(small, speed * t * np.cos(psi[:, None]),
                  speed / w_safe * (np.sin(psi[:, None] + w * t) - np.sin(psi[:, None])))
    dy = np.where(small, speed * t * np.sin(psi[:, None]),
                  -speed / w_safe * (np.cos(psi[:, None] + w * t) - np.cos(psi[:, None])))
    return np.stack([x[:, None] + dx, y[:, None] + dy], -1)


def match_routes(table: TrackTable, road: RoadMap, config: RouteConfig = RouteConfig(),
                 progress: bool = False) -> TrackRoutes:
    """Driven and causal routes of every vehicle track of ``table`` on ``road`` (see the module docstring);
    pedestrian/bicycle tracks get none (unmatched, no causal route)."""
    lanes = _Lanes(road, config)
    by_start, cand_seq, cand_path, cand_turn = _candidate_routes(lanes, config)
    n_rows, n_tracks, w = table.n_rows, table.n_tracks, config.n_points
    matched = np.zeros(n_tracks, bool)
    reason = np.zeros(n_tracks, np.int8)
    path = np.full((n_tracks, w, 2), np.nan, np.float32)
    path_length = np.full(n_tracks, np.nan, np.float32)
    stop_arc = np.full(n_tracks, np.nan, np.float32)
    lateral = np.full(n_rows, np.nan, np.float32)
    causal = np.full(n_rows, -1, np.int64)
    causal_lanelet = np.full(n_rows, -1, np.int64)
    sequences: list[list[int]] = [[] for _ in range(n_tracks)]
    cand_stop = np.asarray([_stop_arc(road, [int(lanes.ids[i]) for i in seq], p) for seq, p in zip(cand_seq, cand_path)],
                           np.float32)
    bounds = np.r_[0, np.flatnonzero(np.diff(table.track)) + 1, n_rows]
    dt = FRAME_MS / 1000.0
    for start, stop in progress_bar(zip(bounds[:-1], bounds[1:]), total=len(bounds) - 1, desc="routes",
                                    disable=not progress):
        if stop <= start:
            continue
        k = int(table.track[start])
        if table.agent_type[k] != AGENT_TYPE_VEHICLE:  # lanes are for vehicles: pedestrians/bicycles get no route
            reason[k] = UNMATCHED_REASONS.index("not_a_vehicle")
            continue
        rows = np.arange(start, stop)
        x, y, psi = table.x[rows], table.y[rows], table.psi[rows]
        cands = lanes.candidates(x, y, psi)
        has_candidate = np.asarray([c[0].size > 0 for c in cands])
        emission = _emissions(cands, len(lanes.ids), config.off_lane_cost)
        # Causal: the lanelet from the past rows, then the route nearest the extrapolated motion.
        current = np.where(has_candidate, _forward_lanelets(emission, lanes.transition), -1)
        frames = table.frame[rows]
        lag = np.minimum(np.arange(len(rows)), config.yaw_rate_window)
        back = np.arange(len(rows)) - lag
        yaw_rate = np.where(lag > 0, _wrap(psi - psi[back]) / np.maximum((frames - frames[back]) * dt, dt), 0.0)
        speed = np.maximum(np.hypot(table.vx[rows], table.vy[rows]), config.causal_min_speed)
        ahead = _extrapolate(x, y, speed * np.cos(psi), speed * np.sin(psi), psi, yaw_rate, config.causal_lookahead)
        for lane in np.unique(current[current >= 0]):
            members = np.flatnonzero(current == lane)
            options = by_start[lane]
            if not options.size:
                continue
            score = np.stack([project_polyline(ahead[members].reshape(-1, 2), cand_path[o])[0]
                              .reshape(len(members), -1).sum(-1) for o in options], -1)
            score = score + 1e-3 * cand_turn[options][None]  # ties (no turn yet): the route that turns least
            causal[rows[members]] = options[np.argmin(score, axis=1)]
            causal_lanelet[rows[members]] = lanes.ids[lane]
        # Driven: Viterbi over every stride-th row (and the last).
        sampled = np.unique(np.r_[np.arange(0, len(rows), config.stride), len(rows) - 1])
        choice, total = _viterbi(emission[sampled], lanes.transition)
        on_candidate = [choice[j] in cands[m][0] for j, m in enumerate(sampled)]
        if np.mean(on_candidate) < config.min_coverage or not np.isfinite(total):
            if np.mean(has_candidate[sampled]) < config.min_coverage:
                reason[k] = UNMATCHED_REASONS.index("no_lane_nearby")
            else:
                reason[k] = UNMATCHED_REASONS.index("no_route" if not np.isfinite(total) else "off_lane")
            continue
        seq: list[int] = []
        cuts: dict[int, tuple[float, float]] = {}
        for m, lane in zip(sampled, choice):
            if seq and seq[-1] == lane:
                continue
            steps = lanes.expansion[(seq[-1], lane)] if seq else [(lane, False)]
            point = np.array([[x[m], y[m]]])
            for step_lane, lane_change in steps:
                if lane_change:  # leave the old lane where this row projects on it, enter the new one there
                    cuts[len(seq) - 1] = (float(project_polyline(point, lanes.centerlines[seq[-1]])[1][0]),
                                          float(project_polyline(point, lanes.centerlines[step_lane])[1][0]))
                seq.append(step_lane)
        line = _sequence_polyline(lanes, seq, cuts)
        resampled = resample_polyline(line, w)
        matched[k] = True
        path[k] = resampled
        path_length[k] = float(np.hypot(*np.diff(resampled, axis=0).T).sum())
        sequences[k] = [int(lanes.ids[i]) for i in seq]
        stop_arc[k] = _stop_arc(road, sequences[k], resampled)
        lateral[rows] = project_polyline(np.stack([x, y], -1), resampled)[0]
    offsets = np.r_[0, np.cumsum([len(s) for s in sequences])].astype(np.int64)
    cand_offsets = np.r_[0, np.cumsum([len(s) for s in cand_seq])].astype(np.int64)
    return TrackRoutes(
        matched=matched, path=path, path_length=path_length, stop_arc=stop_arc,
        lanelets=np.asarray([i for s in sequences for i in s], np.int64), lanelet_offsets=offsets,
        lateral=lateral, causal=causal, causal_lanelet=causal_lanelet,
        candidate_path=cand_path.astype(np.float32), candidate_stop_arc=cand_stop,
        candidate_lanelets=np.asarray([int(lanes.ids[i]) for s in cand_seq for i in s], np.int64),
        candidate_offsets=cand_offsets, unmatched_reason=reason,
    )


def with_routes(scene_set, road: RoadMap, config: RouteConfig = RouteConfig(), progress: bool = False):
    """``scene_set`` (a ``training.data.scenes.SceneSet``) with the routes of its tracks on ``road`` and the map,
    the route parameters and ``route_stats`` in its metadata."""
    routes = match_routes(scene_set.table, road, config, progress)
    metadata = dict(scene_set.metadata)
    metadata["map"] = road.summary()
    metadata["routes"] = {"config": dataclasses.asdict(config), "path": scene_set.config.route_path,
                          "stats": route_stats(routes, scene_set.table)}
    return dataclasses.replace(scene_set, routes=routes, metadata=metadata)


def route_stats(routes: TrackRoutes, table: TrackTable, future_seconds: float = 3.0) -> dict:
    """Figures of ``resp data stats``: share of vehicle tracks matched, lateral distance of their rows to the driven
    path; for the causal choice the share of rows with one, how often its route agrees with the driven one (from
    the row's lanelet on, over the lanelets both hold) and the lateral distance of the position ``future_seconds``
    later to the route chosen now (beside the same for the driven path)."""
    vehicles = table.agent_type == AGENT_TYPE_VEHICLE
    out: dict = {"tracks": int(vehicles.sum()), "matched": int((routes.matched & vehicles).sum())}
    out["matched_fraction"] = out["matched"] / max(out["tracks"], 1)
    if routes.unmatched_reason is not None:  # every unmatched vehicle track, counted by reason
        codes = routes.unmatched_reason[vehicles & ~routes.matched]
        out["unmatched"] = {name: int((codes == k).sum()) for k, name in enumerate(UNMATCHED_REASONS)
                            if k > 1 and (codes == k).any()}
    lat = routes.lateral[routes.matched[table.track] & vehicles[table.track]]
    lat = lat[np.isfinite(lat)]
    out["lateral"] = {"n": int(lat.size), "median": float(np.median(lat)) if lat.size else float("nan"),
                      "p95": float(np.percentile(lat, 95)) if lat.size else float("nan")}
    # Causal choice, on rows of matched vehicle tracks.
    rows = np.flatnonzero(routes.matched[table.track] & vehicles[table.track])
    has = routes.causal[rows] >= 0
    agree = np.zeros(rows.size, bool)
    for n, r in enumerate(rows):
        if not has[n]:
            continue
        driven = routes.track_lanelets(int(table.track[r]))
        lane = int(routes.causal_lanelet[r])
        if lane not in driven:
            continue
        tail = driven[driven.index(lane):]
        chosen = routes.candidate_sequence(int(routes.causal[r]))
        common = min(len(tail), len(chosen))
        agree[n] = tail[:common] == chosen[:common]
    # Position future_seconds later in the same track (same contiguous frames) against the route chosen now.
    step = int(round(future_seconds * 1000 / FRAME_MS))
    later = rows + step
    ok = (later < table.n_rows)
    later = np.where(ok, later, 0)
    ok &= (table.track[later] == table.track[rows]) & (table.frame[later] == table.frame[rows] + step) & has
    future_causal, future_driven = [], []
    for r, r2 in zip(rows[ok], later[ok]):
        point = np.array([[table.x[r2], table.y[r2]]])
        future_causal.append(project_polyline(point, routes.candidate_path[routes.causal[r]])[0][0])
        future_driven.append(routes.lateral[r2])

    def summary(values):
        values = np.asarray(values, np.float64)
        values = values[np.isfinite(values)]
        return {"n": int(values.size), "median": float(np.median(values)) if values.size else float("nan"),
                "p95": float(np.percentile(values, 95)) if values.size else float("nan")}

    out["causal"] = {
        "rows": int(rows.size), "with_route": int(has.sum()),
        "agrees_with_driven": float(agree[has].mean()) if has.any() else float("nan"),
        f"lateral_{future_seconds:g}s_ahead": summary(future_causal),
        f"lateral_{future_seconds:g}s_ahead_driven": summary(future_driven),
    }
    return out


def format_route_stats(stats: dict) -> str:
    """The one ``resp data stats`` line of the issue's contract."""
    lat = stats["lateral"]
    unmatched = stats.get("unmatched") or {}
    why = f" (unmatched: {', '.join(f'{n} {name}' for name, n in unmatched.items())})" if unmatched else ""
    return (f"routes: matched {100 * stats['matched_fraction']:.1f}% of tracks{why}; lateral distance to centerline "
            f"median {lat['median']:.2f} m, p95 {lat['p95']:.2f} m")


def format_causal_stats(stats: dict) -> str:
    """The causal choice beside the driven route (a second line of ``resp data stats``)."""
    causal = stats["causal"]
    ahead = [k for k in causal if k.startswith("lateral_") and not k.endswith("_driven")][0]
    when = ahead[len("lateral_"):-len("_ahead")]
    return (f"  causal route choice: {100 * causal['with_route'] / max(causal['rows'], 1):.1f}% of rows, same route as "
            f"driven in {100 * causal['agrees_with_driven']:.1f}%; lateral distance {when} later median "
            f"{causal[ahead]['median']:.2f} m, p95 {causal[ahead]['p95']:.2f} m "
            f"(driven: {causal[ahead + '_driven']['median']:.2f} m, {causal[ahead + '_driven']['p95']:.2f} m)")
