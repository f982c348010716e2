"""``CBFParams``: the family, gains and geometry of the pairwise CBF, in a module of its own so that the rows of
every kind (``resp_env.cbf``, ``resp_env.pair_barriers``, ``resp_env.conflict_point``) import it without importing
the file that dispatches on kinds (``resp_env.cbf.pair_rows``). ``resp_env.cbf`` re-exports it."""

from __future__ import annotations

import dataclasses

import equinox as eqx

from resp_env.names import CBF_KINDS


RETIRED_FIELDS = ("order_tie",)  # the conflict-point order's cost tie, before issue 34's order key


class CBFParams(eqx.Module):
    """Family, gains and geometry of the pairwise CBF (all static).

    ``kind``: one of ``CBF_KINDS``. ``a1, a2`` (1/s): distance HOCBF gains. ``alpha`` (1/s): collision-cone gain.
    ``cone_speed_floor`` (m/s) and ``cone_distance_floor`` (m): the regularisations of the cone rows (module
    docstring). ``horizon_s``, ``horizon_width_s`` (s) and ``horizon_relax`` (m/s^2): the horizon relaxation.
    ``brake_accel`` (m/s^2): the deceleration each agent of a pair is assumed to contribute in the ``braking``
    barrier (keep it <= the filter's ``u_max``; half of it leaves room for agents in several conflicts);
    ``brake_speed_floor`` (m/s): that barrier's regularisation at contact.

    ``conflict_point`` kind (``resp_env.conflict_point``, docs/filter.md): ``conflict_headway`` (Delta, s: the
    yielder reaches the conflict zone this long after the passer has left it), ``conflict_alpha`` (1/s: the
    crossing row's gain), ``conflict_speed_floor`` (v_f, m/s: speeds along the path below it count as v_f in the
    arrival time), ``conflict_brake`` (m/s^2: the braking an agent may use to yield, and the box under which a
    conflict row must be reachable, else the braking backstop is used), ``follow_a1``, ``follow_a2`` (1/s, 1/s^2:
    the following row's gains), ``follow_gap`` (m: the following distance beyond ``r_i + r_j + margin``),
    ``path_tolerance`` (m: lateral distance under which an agent counts as on another's path),
    ``path_lost_distance`` (m: an agent farther than this from its own path has none: braking backstop only),
    ``conflict_stop_brake`` (m/s^2) and ``conflict_stop_gap`` (m): the yielder's stopping barrier (it can still
    stop this far before the zone at this deceleration; ``resp_env.conflict_point.yield_row``),
    ``order_time_per_decade`` (s: the arrival advantage one decade of ``gamma + beta1`` outweighs in the order at a
    crossing, ``resp_env.conflict_point.order_key``), ``backstop_margin`` (m/s: a pair whose braking barrier is
    below it gets the braking row). (``order_tie``, the cost tie of the rule before issue 34, is dropped when a saved
    config is read: ``from_dict``.) The braking
    backstop uses ``alpha``, ``brake_accel`` and ``brake_speed_floor``.
    """

    a1: float = eqx.field(static=True, default=1.0)
    a2: float = eqx.field(static=True, default=1.0)
    margin: float = eqx.field(static=True, default=0.05)
    min_distance: float = eqx.field(static=True, default=1e-3)
    inert_h: float = eqx.field(static=True, default=1.0)
    kind: str = eqx.field(static=True, default="distance")
    alpha: float = eqx.field(static=True, default=1.0)
    cone_speed_floor: float = eqx.field(static=True, default=0.1)
    cone_distance_floor: float = eqx.field(static=True, default=0.1)
    horizon_s: float = eqx.field(static=True, default=3.0)
    horizon_width_s: float = eqx.field(static=True, default=1.0)
    horizon_relax: float = eqx.field(static=True, default=20.0)
    brake_accel: float = eqx.field(static=True, default=2.5)
    brake_speed_floor: float = eqx.field(static=True, default=0.1)
    conflict_headway: float = eqx.field(static=True, default=1.0)
    conflict_alpha: float = eqx.field(static=True, default=1.0)
    conflict_speed_floor: float = eqx.field(static=True, default=0.5)
    conflict_brake: float = eqx.field(static=True, default=4.0)
    follow_a1: float = eqx.field(static=True, default=2.0)
    follow_a2: float = eqx.field(static=True, default=1.0)
    follow_gap: float = eqx.field(static=True, default=1.0)
    path_tolerance: float = eqx.field(static=True, default=1.0)
    backstop_margin: float = eqx.field(static=True, default=1.0)
    order_time_per_decade: float = eqx.field(static=True, default=1.25)
    path_lost_distance: float = eqx.field(static=True, default=3.0)
    conflict_stop_brake: float = eqx.field(static=True, default=2.0)
    conflict_stop_gap: float = eqx.field(static=True, default=2.0)

    def __check_init__(self) -> None:
        if self.kind not in CBF_KINDS:
            raise ValueError(f"unknown CBF kind {self.kind!r}; choose one of {', '.join(CBF_KINDS)}")

    def to_dict(self) -> dict:
        """Every field, JSON-able (lossless: ``CBFParams.from_dict(p.to_dict()) == p``)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, values: dict) -> "CBFParams":
        """Inverse of ``to_dict``; missing fields take their defaults, unknown ones raise ``ValueError``; fields of
        earlier versions that no longer mean anything (``RETIRED_FIELDS``) are dropped."""
        if isinstance(values, dict):
            values = {k: v for k, v in values.items() if k not in RETIRED_FIELDS}
        return cls(**known_fields(cls, values))


def known_fields(cls: type, values: dict) -> dict:
    """``values`` checked against the fields of dataclass ``cls`` (``ValueError`` naming unknown ones)."""
    if not isinstance(values, dict):
        raise ValueError(f"a {cls.__name__} must be a dictionary; got {type(values).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(values) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} field(s) {sorted(unknown)}; known: {sorted(names)}")
    return dict(values)
