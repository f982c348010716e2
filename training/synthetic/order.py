"""Who passed first in a synthetic dataset, by true gamma and free-flow arrival gap: does the simulation's order
follow gamma where it should, and how many conflicts are within gamma's reach?

For a crossing pair (``training.oracle.conflicts``: the passer reached the conflict point first) each agent's
*free-flow arrival* is the time it entered the recording plus its driven arc length from there to the conflict
point over the desired speed: when it would have got there undisturbed at that speed (an agent that entered
below the desired speed, ``--entry-speed-fraction``, arrives later than this, by the same amount for both agents
of a pair when their entry speeds agree). A pair is *decisive* when its true gammas are ``DECISIVE_RATIO`` or more
apart (one agent of each class of the law). Per bin of the absolute free-flow gap ``gap_bins``: the decisive
pairs, the share where the higher-gamma agent passed first and the share where the earlier free-flow arrival did.
*Within reach*: the gap is below what the conflict-point order key lets gamma overturn,
``order_time_per_decade * log10(gamma ratio)`` (``resp_env.conflict_point``; 1.25 s per decade).
"""

from __future__ import annotations

import numpy as np

from training.oracle.yield_eval import DECISIVE_RATIO, auc

GAP_BINS_S = (0.0, 0.5, 1.0, 1.5, 2.5, 4.0, np.inf)


def free_flow_arrival(table, track: int, point: np.ndarray, desired_speed: float) -> float:
    """Seconds: the track's first frame time plus its driven arc length to its closest approach of ``point (2,)``
    over ``desired_speed``."""
    rows = np.flatnonzero(table.track == track)
    xy = np.stack([table.x[rows], table.y[rows]], -1)
    k = int(np.argmin(np.linalg.norm(xy - point, axis=1)))
    arc = float(np.linalg.norm(np.diff(xy[: k + 1], axis=0), axis=1).sum())
    return float(table.frame[rows[0]]) / 10.0 + arc / desired_speed


def order_by_gap(table, truth: np.ndarray, conflicts, desired_speed: float, order_time_per_decade: float = 1.25,
                 gap_bins=GAP_BINS_S) -> dict:
    """The module docstring's table for ``conflicts`` (``training.oracle.conflicts.Conflict``) of a track ``table`` with
    ``truth (K_tracks,)`` true gammas."""
    if not conflicts:
        return {"n_pairs": 0, "bins": []}
    gap = np.array([free_flow_arrival(table, c.yielder, c.point, desired_speed)
                    - free_flow_arrival(table, c.passer, c.point, desired_speed) for c in conflicts])
    gamma = np.array([[truth[c.yielder], truth[c.passer]] for c in conflicts])  # (K, 2) yielder, passer
    log_ratio = np.abs(np.log10(gamma[:, 0] / gamma[:, 1]))
    decisive = log_ratio >= np.log10(DECISIVE_RATIO)
    higher_first = gamma[:, 1] > gamma[:, 0]
    earlier_first = gap > 0  # the yielder's free-flow arrival was the later one
    bins = []
    for low, high in zip(gap_bins[:-1], gap_bins[1:]):
        m = decisive & (np.abs(gap) >= low) & (np.abs(gap) < high)
        bins.append({"gap_s": [low, None if np.isinf(high) else high], "n_decisive": int(m.sum()),
                     "higher_gamma_first": float(higher_first[m].mean()) if m.any() else None,
                     "earlier_arrival_first": float(earlier_first[m].mean()) if m.any() else None})
    reach = decisive & (np.abs(gap) < order_time_per_decade * log_ratio)
    return {"n_pairs": len(conflicts), "n_decisive": int(decisive.sum()),
            "free_flow_gap_quantiles_s": dict(zip(("p10", "p25", "p50", "p75", "p90"),
                                                  np.round(np.percentile(np.abs(gap), [10, 25, 50, 75, 90]), 2).tolist())),
            "n_within_reach": int(reach.sum()),
            "auc_true_within_reach": auc(gamma[reach, 0], gamma[reach, 1]) if reach.any() else None,
            "auc_true_beyond_reach": auc(gamma[~reach & decisive, 0], gamma[~reach & decisive, 1])
            if (~reach & decisive).any() else None,
            "bins": bins}


__all__ = ["GAP_BINS_S", "free_flow_arrival", "order_by_gap"]
