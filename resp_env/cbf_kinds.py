"""The CBF kinds as one table (``KINDS``): for each name of ``resp_env.names.CBF_KINDS``, its pair rows, its start
condition and the gain fields a single gain sets. ``resp_env.cbf`` dispatches through it (rows, admission) and
``with_gain`` / ``gain_of`` read it, so a new kind is one entry here (plus its name in ``CBF_KINDS``), not a
branch in each of them. Derivations: docs/filter.md, "CBF kinds: what each guarantees".

Every row function takes the pair quantities ``dp, dv (..., P, 2)`` (i minus j), ``r (..., P)`` (radius sum plus
margin), ``dist (..., P)`` (``|dp|`` floored at ``min_distance``) and the ``CBFParams``, and returns the unit
``normal (..., P, 2)`` and ``h (..., P)`` of the difference row ``normal . (u_i - u_j) + h >= -eps``. Every start
barrier takes the same inputs and returns the value that must be ``>= 0`` for the pair to start
(``resp_env.cbf.start_conditions``).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax.numpy as jnp
from jaxtyping import Array

from resp_env.cbf_params import CBFParams
from resp_env.names import CBF_KINDS
from resp_env.pair_barriers import _braking_barrier, _braking_rows


def _safe_norm(x: Array, floor: float) -> Array:
    """``max(|x|, floor)`` over the last axis with a finite gradient at ``x = 0``."""
    sq = jnp.sum(x**2, axis=-1)
    return jnp.sqrt(jnp.maximum(sq, floor**2))


def _distance_rows(dp, dv, r, dist, params: CBFParams):
    """The distance HOCBF on ``b = |dp|^2 - r^2``: ``bdd + (a1 + a2) bd + a1 a2 b >= -eps``, divided by ``2 D``."""
    b = jnp.sum(dp**2, axis=-1) - r**2
    bd = 2.0 * jnp.sum(dp * dv, axis=-1)
    drift = 2.0 * jnp.sum(dv**2, axis=-1) + (params.a1 + params.a2) * bd + params.a1 * params.a2 * b
    return dp / dist[..., None], drift / (2.0 * dist)


def _distance_start(dp, dv, r, dist, params: CBFParams):
    """``psi1 = bd + a1 b``."""
    return 2.0 * jnp.sum(dp * dv, axis=-1) + params.a1 * (jnp.sum(dp**2, axis=-1) - r**2)


def _cone_rows(dp, dv, r, dist, params: CBFParams, horizon: bool = False):
    """The collision cone ``h = dp.dv + V_q s`` (``hdot + alpha h >= -eps``); ``horizon``: relaxed for pairs
    whose time to contact exceeds ``horizon_s`` (``collision_cone_horizon``)."""
    v0 = params.cone_speed_floor
    dist_sq = jnp.sum(dp**2, axis=-1)
    outside = dist_sq > r**2
    s = jnp.sqrt(jnp.maximum(dist_sq - r**2, 0.0) + params.cone_distance_floor**2)
    speed_reg = jnp.sqrt(jnp.sum(dv**2, axis=-1) + v0**2)  # sqrt(V^2 + v0^2)
    speed_q = speed_reg - v0  # V_q
    closing = jnp.sum(dp * dv, axis=-1)
    h = closing + speed_q * s
    coefficient = dp + (s / speed_reg)[..., None] * dv
    ds_dt = jnp.where(outside, closing / s, 0.0)
    drift = jnp.sum(dv**2, axis=-1) + speed_q * ds_dt + params.alpha * h
    if horizon:
        floor = v0 * params.cone_distance_floor
        root = jnp.sqrt(jnp.maximum(closing**2 - jnp.sum(dv**2, axis=-1) * s**2, 0.0) + floor**2)
        t_contact = s**2 / (jnp.maximum(-closing, 0.0) + root)
        excess = jnp.maximum(t_contact - params.horizon_s, 0.0) / params.horizon_width_s
        relax = params.horizon_relax * excess**2 / (1.0 + excess**2)
    else:
        relax = 0.0
    scale = _safe_norm(coefficient, params.min_distance)
    return coefficient / scale[..., None], drift / scale + relax


def _cone_start(dp, dv, r, dist, params: CBFParams):
    """The cone's ``h = dp.dv + V_q s``."""
    speed_reg = jnp.sqrt(jnp.sum(dv**2, axis=-1) + params.cone_speed_floor**2)
    s = jnp.sqrt(jnp.maximum(jnp.sum(dp**2, axis=-1) - r**2, 0.0) + params.cone_distance_floor**2)
    return jnp.sum(dp * dv, axis=-1) + (speed_reg - params.cone_speed_floor) * s


def _braking_start(dp, dv, r, dist, params: CBFParams):
    """The braking barrier ``h_q``."""
    return _braking_barrier(jnp.sum(dp * dv, axis=-1) / dist, dist - r, params)


class CBFKind(NamedTuple):
    """One kind: ``rows`` and ``start_barrier`` (module docstring), ``gain_fields`` (the ``CBFParams`` fields one
    class-K gain sets, the first of them read back by ``gain_of``), ``uses_paths`` (its rows need the agents' paths;
    without them it is its ``rows``, the braking backstop)."""

    rows: Callable
    start_barrier: Callable
    gain_fields: tuple[str, ...]
    uses_paths: bool = False


KINDS: dict[str, CBFKind] = {
    "distance": CBFKind(_distance_rows, _distance_start, ("a1", "a2")),
    "collision_cone": CBFKind(_cone_rows, _cone_start, ("alpha",)),
    "collision_cone_horizon": CBFKind(functools.partial(_cone_rows, horizon=True), _cone_start, ("alpha",)),
    "braking": CBFKind(_braking_rows, _braking_start, ("alpha",)),
    # The crossing and following rows are resp_env.conflict_point's; these are its braking backstop.
    "conflict_point": CBFKind(_braking_rows, _braking_start, ("alpha", "conflict_alpha"), uses_paths=True),
}
assert tuple(KINDS) == CBF_KINDS, "KINDS and resp_env.names.CBF_KINDS name the same kinds, in the same order"


def cbf_kind(name: str) -> CBFKind:
    """The table entry of kind ``name`` (``ValueError`` naming the kinds for an unknown one)."""
    try:
        return KINDS[name]
    except KeyError:
        raise ValueError(f"unknown CBF kind {name!r}; choose one of {', '.join(KINDS)}") from None


def with_gain(cbf: CBFParams, gain: float) -> CBFParams:
    """``cbf`` with its class-K gain set to ``gain`` (1/s): every gain field of its kind (``a1 = a2`` of the
    distance HOCBF, ``alpha`` of the others; ``conflict_point``: its crossing rows' ``conflict_alpha`` and its
    backstop's ``alpha``)."""
    return dataclasses.replace(cbf, **dict.fromkeys(cbf_kind(cbf.kind).gain_fields, gain))


def gain_of(cbf: CBFParams) -> float:
    """The class-K gain ``with_gain`` sets (the first gain field of the kind)."""
    return getattr(cbf, cbf_kind(cbf.kind).gain_fields[0])
