"""Conflict labels that mean yielding: ONE definition shared by ``resp eval transformer --yield`` and
``resp eval oracle``.

Candidates (``find_candidates``; over the ``split`` part of the tracks of a scene cache, recordings separate):
for two tracks, the closest approach of their *paths* ``min_{ta, tb} |p_A(ta) - p_B(tb)|`` at the frames
``(ta*, tb*)``. A candidate crosses: that distance is below ``conflict_distance`` (2 m), the two frames are at
least ``min_time_gap`` (1 s) apart (not side by side) and the headings there differ by at least
``min_heading_deg`` (30 degrees: not following in one lane). The agent reaching the conflict point later is the
*yielder*; ``t_pass = min(ta*, tb*)`` is the frame the *passer* reaches it, ``pet`` (post-encroachment time) is
``|ta* - tb*|`` in seconds.

Label rules (``label_conflicts``), applied in this order; ``ConflictLabels.removed`` counts what each removes:

1. ``pet``: post-encroachment time at most ``max_pet_s`` (8 s: a stop, a wait and a start). A yielder that
   reaches the point 15-29 s after the passer did not give way to it.
2. ``distance``: at ``t_pass`` the yielder is within ``max_yielder_distance`` (30 m) of the conflict point (it
   was close enough to have been held up by the passer).
3. ``queue``: at ``t_pass`` the yielder is not standing in a queue: no other vehicle (not the passer) is ahead of
   it within ``queue_distance`` (12 m) along its heading, less than ``queue_lateral`` (2 m) to the side, heading
   within ``queue_heading_deg`` (30 degrees) of it. A car waiting behind another car waits for that car.
4. ``scorable``: both agents are observed in the split at the shortest lead's frame ``t_pass - min(leads_s)``
   (1 s). Longer leads score the pairs observed at their frame (fast passers often enter the recorded area less
   than 4 s before the point), so each lead states its own pair count; the window (leads 1-4 s) averages over
   the leads at which a pair is observed.

Pair scenes (``pair_samples``): at lead L the pair is scored in a scene at frame ``t_pass - L`` holding both
agents: the cached scene of the yielder (or of the passer) when it holds the other among its nearest slots,
else a scene built for the pair (yielder in slot 0, passer in slot 1, then the nearest others), materialised by
``training.data.scenes.materialize`` exactly like the cached ones.

``conflict_report`` prints conflicts as tables (speed, distance to the point, constant-velocity arrival, around
``t_pass``) for a look by eye (``resp data conflicts``).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from training.data.interaction import recording_of_file
from training.data.scenes import materialize

FRAMES_PER_S = 10
RULES = ("pet", "distance", "queue", "scorable")


@dataclasses.dataclass(frozen=True)
class ConflictRules:
    """Candidate geometry and label rules (module docstring); recorded in ``yield.json`` / ``oracle.json``."""

    conflict_distance: float = 2.0
    min_time_gap: float = 1.0
    min_heading_deg: float = 30.0
    max_pet_s: float = 8.0
    max_yielder_distance: float = 30.0
    queue_distance: float = 12.0
    queue_lateral: float = 2.0
    queue_heading_deg: float = 30.0
    leads_s: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0)
    stride: int = 2  # path points every `stride` frames for the closest-approach search


@dataclasses.dataclass(frozen=True)
class Conflict:
    yielder: int  # track index
    passer: int
    t_pass: int  # frame the passer reaches the conflict point
    point: np.ndarray  # (2,) conflict point (midpoint of the two path points)
    pet: float = 0.0  # post-encroachment time (s): the yielder reaches the point this much later


@dataclasses.dataclass(frozen=True)
class ConflictLabels:
    """``conflicts``: the kept pairs; ``n_candidates``; ``removed``: rule -> count removed (in ``RULES`` order);
    ``rules``: the settings."""

    conflicts: list[Conflict]
    n_candidates: int
    removed: dict
    rules: ConflictRules

    def to_json(self) -> dict:
        return {"n_candidates": self.n_candidates, "removed": dict(self.removed), "n_kept": len(self.conflicts),
                "rules": dataclasses.asdict(self.rules), "order": list(RULES)}


def split_rows(scene_set, split: str | None) -> np.ndarray:
    """Rows of the table that are egos of ``split``'s scenes (that split's part of every track; ``None``: all)."""
    return np.unique(scene_set.scene_rows[scene_set.indices(split), 0])


def find_candidates(scene_set, rules: ConflictRules = ConflictRules(), split: str | None = "test") -> list[Conflict]:
    """Crossing pairs of the tracks' ``split`` part (module docstring; ``None``: whole tracks), unlabelled."""
    table = scene_set.table
    rows = split_rows(scene_set, split)
    recording = recording_of_file(table.files)[table.row_source]
    by_track: dict[int, np.ndarray] = {}
    for track in np.unique(table.track[rows]):
        r = rows[table.track[rows] == track]
        by_track[int(track)] = r[:: rules.stride]
    tracks = sorted(by_track)
    out = []
    cos_min = np.cos(np.radians(rules.min_heading_deg))
    for a_i, a in enumerate(tracks):
        ra = by_track[a]
        pa = np.stack([table.x[ra], table.y[ra]], -1)
        for b in tracks[a_i + 1:]:
            rb = by_track[b]
            if recording[ra[0]] != recording[rb[0]]:
                continue
            # Only pairs present within 10 s of each other can be in one scene at a lead time.
            if table.frame[rb].min() > table.frame[ra].max() + 100 or table.frame[ra].min() > table.frame[rb].max() + 100:
                continue
            pb = np.stack([table.x[rb], table.y[rb]], -1)
            d = np.linalg.norm(pa[:, None] - pb[None], axis=-1)
            ia, ib = np.unravel_index(np.argmin(d), d.shape)
            if d[ia, ib] >= rules.conflict_distance:
                continue
            fa, fb = int(table.frame[ra[ia]]), int(table.frame[rb[ib]])
            if abs(fa - fb) < rules.min_time_gap * FRAMES_PER_S:
                continue
            va = np.array([table.vx[ra[ia]], table.vy[ra[ia]]])
            vb = np.array([table.vx[rb[ib]], table.vy[rb[ib]]])
            na, nb = np.linalg.norm(va), np.linalg.norm(vb)
            if na < 0.1 or nb < 0.1 or va @ vb / (na * nb) > cos_min:
                continue
            point = 0.5 * (pa[ia] + pb[ib])
            yielder, passer = (a, b) if fa > fb else (b, a)
            out.append(Conflict(yielder=yielder, passer=passer, t_pass=min(fa, fb), point=point,
                                pet=abs(fa - fb) / FRAMES_PER_S))
    return out


class _Rows:
    """``(track, frame) -> row`` over a set of rows, and the rows of each recording frame (for the queue rule)."""

    def __init__(self, scene_set, rows: np.ndarray) -> None:
        table = scene_set.table
        self.table = table
        self.recording = recording_of_file(table.files)[table.row_source]
        self.of = {(int(table.track[r]), int(table.frame[r])): int(r) for r in rows}
        all_rows = np.arange(table.n_rows)
        key = self.recording * (int(table.frame.max()) + 1) + table.frame
        order = np.argsort(key, kind="stable")
        self._order, self._key = all_rows[order], key[order]
        self._span = int(table.frame.max()) + 1

    def at_frame(self, row: int) -> np.ndarray:
        """Every row of the recording frame of ``row`` (all splits: neighbours are neighbours)."""
        k = self.recording[row] * self._span + self.table.frame[row]
        lo, hi = np.searchsorted(self._key, [k, k + 1])
        return self._order[lo:hi]

    def state(self, row: int) -> np.ndarray:
        t = self.table
        return np.array([t.x[row], t.y[row], t.vx[row], t.vy[row]], np.float64)


def _any_row(scene_set, track: int, frame: int) -> int | None:
    table = scene_set.table
    hit = np.flatnonzero((table.track == track) & (table.frame == frame))
    return int(hit[0]) if hit.size else None


def in_queue(scene_set, index: _Rows, row: int, exclude_track: int, rules: ConflictRules) -> bool:
    """Is the agent of ``row`` behind another vehicle (not ``exclude_track``) at that frame (rule 3)?"""
    table = scene_set.table
    heading = float(table.psi[row])
    forward = np.array([np.cos(heading), np.sin(heading)])
    left = np.array([-forward[1], forward[0]])
    cos_max = np.cos(np.radians(rules.queue_heading_deg))
    for other in index.at_frame(row):
        if other == row or int(table.track[other]) == exclude_track or table.row_agent_type[other] != 0:
            continue
        d = np.array([table.x[other] - table.x[row], table.y[other] - table.y[row]])
        ahead, side = float(d @ forward), float(d @ left)
        if 0.0 < ahead <= rules.queue_distance and abs(side) < rules.queue_lateral:
            if np.cos(float(table.psi[other]) - heading) >= cos_max:
                return True
    return False


def label_conflicts(scene_set, candidates: list[Conflict], rules: ConflictRules = ConflictRules(),
                    split: str | None = "test") -> ConflictLabels:
    """Apply the label rules (module docstring) to ``candidates``; count what each removes."""
    index = _Rows(scene_set, split_rows(scene_set, split))
    removed = {name: 0 for name in RULES}
    kept = []
    for c in candidates:
        if c.pet > rules.max_pet_s + 1e-9:
            removed["pet"] += 1
            continue
        row_y = _any_row(scene_set, c.yielder, c.t_pass)
        if row_y is None or np.hypot(*(index.state(row_y)[:2] - c.point)) > rules.max_yielder_distance:
            removed["distance"] += 1
            continue
        if in_queue(scene_set, index, row_y, c.passer, rules):
            removed["queue"] += 1
            continue
        frame = c.t_pass - int(round(min(rules.leads_s) * FRAMES_PER_S))
        if not all((track, frame) in index.of for track in (c.yielder, c.passer)):
            removed["scorable"] += 1
            continue
        kept.append(c)
    return ConflictLabels(conflicts=kept, n_candidates=len(candidates), removed=removed, rules=rules)


def yield_conflicts(scene_set, rules: ConflictRules = ConflictRules(), split: str | None = "test") -> ConflictLabels:
    """The labelled conflicts of ``split`` (the one public entry point: candidates, then the label rules)."""
    return label_conflicts(scene_set, find_candidates(scene_set, rules, split), rules, split)


def cv_arrival(state: np.ndarray, point: np.ndarray) -> float:
    """Constant-speed arrival time (s) at ``point`` of ``state [x, y, vx, vy]``: distance / speed (the path to a
    conflict point bends for turning agents, so the distance is not projected on the velocity); inf below
    0.1 m/s."""
    speed = float(np.hypot(state[2], state[3]))
    if speed < 0.1:
        return float("inf")
    return float(np.hypot(*(point - state[:2]))) / speed


def _nearest_rows(scene_set, index: _Rows, first: list[int], n_max: int) -> np.ndarray:
    """Slot rows ``(n_max,)``: ``first`` rows, then the nearest other rows of that frame (-1 padded)."""
    table = scene_set.table
    others = [int(r) for r in index.at_frame(first[0]) if int(r) not in first]
    p0 = np.array([table.x[first[0]], table.y[first[0]]])
    others.sort(key=lambda r: float(np.hypot(table.x[r] - p0[0], table.y[r] - p0[1])))
    rows = (first + others)[:n_max]
    return np.array(rows + [-1] * (n_max - len(rows)), np.int64)


def pair_scene_rows(scene_set, conflicts: list[Conflict], lead_s: float, split: str | None = "test"):
    """For each conflict at lead ``lead_s``: ``(scene_rows (n_max,), yielder slot, passer slot, built)`` or None
    when an agent is not observed in the split at ``t_pass - lead`` (``built``: no cached scene held both)."""
    index = _Rows(scene_set, split_rows(scene_set, split))
    ids = scene_set.indices(split)
    scene_of_ego = {int(scene_set.scene_rows[s, 0]): int(s) for s in ids}
    lead = int(round(lead_s * FRAMES_PER_S))
    out = []
    for c in conflicts:
        frame = c.t_pass - lead
        r_y, r_p = index.of.get((c.yielder, frame)), index.of.get((c.passer, frame))
        if r_y is None or r_p is None:
            out.append(None)
            continue
        hit = None
        for ego, other in ((r_y, r_p), (r_p, r_y)):
            s = scene_of_ego.get(ego)
            if s is None:
                continue
            slots = scene_set.scene_rows[s]
            where = np.flatnonzero(slots == other)
            if where.size:
                sy, sp = (0, int(where[0])) if ego == r_y else (int(where[0]), 0)
                hit = (slots.copy(), sy, sp, False)
                break
        if hit is None:
            hit = (_nearest_rows(scene_set, index, [r_y, r_p], scene_set.scene_rows.shape[1]), 0, 1, True)
        out.append(hit)
    return out


@dataclasses.dataclass(frozen=True)
class PairScenes:
    """The pair scenes of some conflicts at one lead. ``samples``: ``SceneSample`` batch (NumPy, the cache's
    desired policy) over the conflicts observed at that lead (None if none); ``keep (K,)``: their indices into
    the conflict list; ``slots (K, 2)``: (yielder, passer) slot; ``arrivals (K, 2)``: their constant-velocity
    arrivals at the conflict point (s, inf when standing); ``n_built``: scenes built for the pair (no cached
    scene held both agents)."""

    samples: object
    keep: np.ndarray
    slots: np.ndarray
    arrivals: np.ndarray
    n_built: int


def pair_samples(scene_set, conflicts: list[Conflict], lead_s: float, split: str | None = "test") -> PairScenes:
    """The pair scenes of ``conflicts`` at ``lead_s`` (module docstring)."""
    found = pair_scene_rows(scene_set, conflicts, lead_s, split)
    keep = [k for k, h in enumerate(found) if h is not None]
    if not keep:
        return PairScenes(None, np.zeros(0, int), np.zeros((0, 2), int), np.zeros((0, 2)), 0)
    rows = np.stack([found[k][0] for k in keep])
    custom = dataclasses.replace(scene_set, scene_rows=rows, split=np.ones(len(rows), scene_set.split.dtype))
    samples = materialize(custom, np.arange(len(rows)))
    slots = np.array([[found[k][1], found[k][2]] for k in keep], int)
    t = scene_set.table
    arrivals = np.array([[cv_arrival(np.array([t.x[r], t.y[r], t.vx[r], t.vy[r]]), conflicts[k].point)
                          for r in (rows[i, slots[i, 0]], rows[i, slots[i, 1]])] for i, k in enumerate(keep)])
    return PairScenes(samples, np.array(keep, int), slots, arrivals, int(sum(found[k][3] for k in keep)))


def conflict_table(scene_set, c: Conflict, offsets_s=(-4.0, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0)) -> str:
    """One conflict as a markdown table around ``t_pass``: per offset, each agent's speed (m/s), distance to the
    point (m) and constant-velocity arrival (s)."""
    table = scene_set.table
    ids = table.track_id
    lines = [f"yielder {ids[c.yielder]} -> passer {ids[c.passer]}, t_pass frame {c.t_pass}, PET {c.pet:.1f} s, "
             f"point ({c.point[0]:.1f}, {c.point[1]:.1f})", "",
             "| t - t_pass (s) | yielder speed | yielder dist | yielder CV arrival | passer speed | passer dist "
             "| passer CV arrival |", "|---|---|---|---|---|---|---|"]
    for off in offsets_s:
        frame = c.t_pass + int(round(off * FRAMES_PER_S))
        cells = []
        for track in (c.yielder, c.passer):
            r = _any_row(scene_set, track, frame)
            if r is None:
                cells += ["-", "-", "-"]
                continue
            s = np.array([table.x[r], table.y[r], table.vx[r], table.vy[r]])
            cells += [f"{np.hypot(s[2], s[3]):.1f}", f"{np.hypot(*(s[:2] - c.point)):.1f}", f"{cv_arrival(s, c.point):.1f}"]
        lines.append(f"| {off:+.0f} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def conflict_report(scene_set, n: int = 5, seed: int = 0, rules: ConflictRules = ConflictRules(),
                    split: str | None = "test", removed_too: bool = False) -> str:
    """``n`` random labelled conflicts (or candidates the rules removed, ``removed_too``) as tables."""
    labels = yield_conflicts(scene_set, rules, split)
    pool = labels.conflicts
    if removed_too:
        kept = {(c.yielder, c.passer, c.t_pass) for c in pool}
        pool = [c for c in find_candidates(scene_set, rules, split) if (c.yielder, c.passer, c.t_pass) not in kept]
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(pool), min(n, len(pool)), replace=False) if pool else []
    head = (f"{labels.n_candidates} candidates, {len(labels.conflicts)} kept; removed: "
            + ", ".join(f"{k} {v}" for k, v in labels.removed.items()) + "\n\n")
    return head + "\n".join(conflict_table(scene_set, pool[int(k)]) for k in sorted(pick))


__all__ = ["Conflict", "ConflictLabels", "ConflictRules", "RULES", "conflict_report", "conflict_table",
           "PairScenes", "cv_arrival", "find_candidates", "label_conflicts", "pair_samples", "pair_scene_rows", "yield_conflicts"]
