"""Rows calibrated on the training split for the constraint-only oracle (issue 17, item 5).

The paper's reading of gamma (a share of a constraint) needs rows that recorded drivers *satisfy*: a row that
the recorded (state, control) violates forces, wherever it binds, a correction the driver did not make. For each
candidate in ``GRID`` (kind, gain, radius margin, horizon, radius scale) the recorded controls of training-split
scenes are put into every present pair's row (``resp_env.cbf.pair_condition``):

- ``violated``: share of present pairs with ``n.(u_i - u_j) + h < -tolerance``;
- ``near``: share with ``0 <= n.(u_i - u_j) + h < near_band`` (m/s^2): rows the recorded data sits on, the only
  ones that can bind at a fit without forcing a correction.

``calibrate`` keeps the candidates with ``violated <= max_violation`` and picks the one with the largest ``near``
(ties: the first in ``GRID`` order). ``resp eval oracle --cbf calibrated`` uses it and records the whole grid in
``calibration.json``.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from resp_env.cbf import CBFParams, pair_condition, pair_rows
from resp_env.cbf_kinds import with_gain
from training.progress import progress_bar

GRID = tuple(
    [("distance", g, m, 3.0, s) for g, m, s in itertools.product((0.5, 1.0, 2.0, 4.0, 8.0), (0.0, 0.5, 1.0), (1.0, 1.5))]
    + [("collision_cone_horizon", g, m, h, s) for g, m, h, s in
       itertools.product((0.5, 1.0, 2.0, 4.0), (0.0, 0.5, 1.0), (1.0, 2.0, 3.0), (1.0, 1.5))]
)


@dataclasses.dataclass(frozen=True)
class Calibration:
    """The chosen candidate: its rows ``cbf`` (the filter spec's ``CBFParams``), the disc ``radius_scale``, and
    its ``violated`` / ``near`` shares (module docstring)."""

    cbf: CBFParams
    radius_scale: float
    violated: float
    near: float

    def to_json(self) -> dict:
        return {"cbf": self.cbf.to_dict(), "radius_scale": self.radius_scale, "violated": self.violated,
                "near": self.near}

    @classmethod
    def from_json(cls, values: dict) -> "Calibration":
        """Inverse of ``to_json``; a calibration saved flat by an earlier version (``kind``, ``gain``, ``margin``,
        ``horizon_s``) gets the rows those fields made."""
        values = dict(values)
        if "cbf" not in values:
            values["cbf"] = cbf_params(values.pop("kind"), values.pop("gain"), values.pop("margin"),
                                       values.pop("horizon_s"))
        elif isinstance(values["cbf"], dict):
            values["cbf"] = CBFParams.from_dict(values["cbf"])
        return cls(**values)


def cbf_params(kind: str, gain: float, margin: float, horizon_s: float) -> CBFParams:
    """The rows of one grid candidate (the CBF defaults otherwise)."""
    return with_gain(CBFParams(kind=kind, margin=margin, horizon_s=horizon_s), gain)


def row_shares(samples, kind, gain, margin, horizon_s, radius_scale, tolerance=1e-3, near_band=0.5) -> tuple[float, float]:
    """``(violated, near)`` shares of present pairs for one candidate (module docstring)."""
    params = cbf_params(kind, gain, margin, horizon_s)

    @jax.jit
    def values(states, radii, present, u):
        rows = pair_rows(states, radii * radius_scale, present, params)
        return pair_condition(rows, u), rows.present

    v, p = (np.asarray(a) for a in values(jnp.asarray(samples.states), jnp.asarray(samples.radii),
                                           jnp.asarray(samples.present), jnp.asarray(samples.u)))
    v = v[p]
    if v.size == 0:
        return float("nan"), float("nan")
    return float(np.mean(v < -tolerance)), float(np.mean((v >= -tolerance) & (v < near_band)))


def calibrate(samples, max_violation: float = 0.01, grid=GRID, progress: bool = False) -> tuple[Calibration, list[dict]]:
    """The chosen candidate and every candidate's shares (module docstring)."""
    table = []
    for kind, gain, margin, horizon_s, scale in progress_bar(grid, desc="calibrate rows", disable=not progress):
        violated, near = row_shares(samples, kind, gain, margin, horizon_s, scale)
        table.append({"kind": kind, "gain": gain, "margin": margin, "horizon_s": horizon_s, "radius_scale": scale,
                      "violated": violated, "near": near})
    ok = [row for row in table if np.isfinite(row["violated"]) and row["violated"] <= max_violation]
    if not ok:
        raise ValueError(f"no CBF candidate keeps the recorded controls' violations under {max_violation:.1%}")
    best = max(ok, key=lambda row: row["near"])
    return Calibration.from_json(best), table
