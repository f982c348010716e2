"""Constraint activity of recorded traffic: does a CBF family bind on the controls people actually used?

For every scene of a split (the ego and its ``n_max - 1`` nearest agents at T, world frame, recorded velocities
and recorded controls ``u`` = ``SceneSet.control``), for each CBF family and gain (``resp_env.cbf``):

- ``pair_violation``: share of present pairs within ``pair_range`` (m) whose row is violated by the recorded
  controls, ``n_p.(u_i - u_j) + h_p < -tolerance``;
- ``scene_violation``: share of scenes with at least one such pair ("constraints bind in X% of scenes");
- ``changed_controls``: share of present agents' controls that the filter moves by more than ``change_tol``
  (m/s^2) when every gamma is 1000 and u_des is the recorded control (the filter's own verdict: what it would
  have to change even for maximally unresponsive agents); ``changed_mse`` is the mean squared change.

Geometry (``resp_env.geometry``): the single-disc kinds use one radius per agent; ``discs2``/``discs3`` put 2-3
discs along the recorded heading and take each pair's row between its closest discs (the filter solve then uses
the same multi-disc rows: ``resp_env.filter.responsibility_filter(..., offsets=...)``, with its convergence check;
``unconverged_scenes`` counts the scenes it did not solve, which got its safe fallback).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from resp_env.cbf import CBFParams, pair_indices
from resp_env.cbf_kinds import with_gain
from resp_env.filter import FilterInputs, FilterParams, FilterResult, binding_pairs, responsibility_filter
from resp_env.geometry import disc_offsets, disc_radius
from resp_env.names import parse_kind_gain
from training.data.routes import paths_ahead

DEFAULT_FAMILIES = (
    ("distance", 1.0), ("distance", 2.0), ("distance", 4.0),
    ("collision_cone", 1.0), ("collision_cone", 2.0), ("collision_cone", 4.0),
    ("collision_cone_horizon", 1.0), ("collision_cone_horizon", 2.0),
)


# Flat filter fields of an ActivityConfig recorded by earlier versions (stats.json's "config").
_LEGACY_CBF_FIELDS = ("margin", "horizon_s")


@dataclasses.dataclass(frozen=True)
class ActivityConfig:
    """What is measured (recorded in stats.json). ``families``: ``(kind, gain)`` with gain = ``a1 = a2`` for
    ``distance`` and ``alpha`` for the cone kinds (``resp_env.cbf_kinds.with_gain``); ``filter``: the filter spec every
    family starts from (its CBF's kind and gain are the family's; margin 0: the recorded discs as they are)."""

    families: tuple[tuple[str, float], ...] = DEFAULT_FAMILIES
    geometry: str = "half_width"
    pair_range: float = 30.0
    filter: FilterParams = FilterParams(cbf=CBFParams(margin=0.0))
    tolerance: float = 1e-6
    change_tol: float = 0.01
    gamma: float = 1000.0
    chunk: int = 2048
    pedestrian_radius: float = 0.5

    def family_filter(self, kind: str, gain: float) -> FilterParams:
        """``filter`` with the rows of family ``kind@gain``."""
        cbf = with_gain(dataclasses.replace(self.filter.cbf, kind=kind), gain)
        return dataclasses.replace(self.filter, cbf=cbf)

    def to_json(self) -> dict:
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return values | {"families": [list(f) for f in self.families], "filter": self.filter.to_dict()}

    @classmethod
    def from_json(cls, values: dict) -> "ActivityConfig":
        """Inverse of ``to_json``; a config of an earlier version (flat ``margin``, ``horizon_s``) gets the filter
        spec those fields made."""
        values = dict(values)
        flat = {name: values.pop(name) for name in _LEGACY_CBF_FIELDS if name in values}
        if flat:
            values["filter"] = dataclasses.replace(cls.filter, cbf=dataclasses.replace(cls.filter.cbf, **flat))
        elif isinstance(values.get("filter"), dict):
            values["filter"] = FilterParams.from_dict(values["filter"])
        if "families" in values:
            values["families"] = tuple((str(kind), float(gain)) for kind, gain in values["families"])
        return cls(**values)


def parse_families(text: str) -> tuple[tuple[str, float], ...]:
    """``"distance@4,collision_cone@1"`` -> ``(("distance", 4.0), ("collision_cone", 1.0))``: comma-separated
    ``KIND@GAIN`` (``resp_env.names.parse_kind_gain``, the gain required)."""
    return tuple(parse_kind_gain(item, "--families", gain_required=True) for item in text.split(","))


def scene_arrays(scene_set, indices: np.ndarray, config: ActivityConfig) -> dict[str, np.ndarray]:
    """World-frame ``states (S, N, 4)``, ``u (S, N, 2)``, ``present (S, N)``, ``radii (S, N)``, ``offsets
    (S, N, K, 2)`` of the scenes ``indices`` at their time T, and each slot's path ahead ``paths (S, N, W, 2)``
    with ``path_mask (S, N, W)`` (all invalid when the cache has no routes: the ``conflict_point`` kind is then
    its braking backstop)."""
    table = scene_set.table
    rows = scene_set.scene_rows[indices]
    present = rows >= 0
    safe = np.where(present, rows, 0)
    states = np.stack([table.x[safe], table.y[safe], table.vx[safe], table.vy[safe]], -1)
    length, width = table.length[safe], table.width[safe]
    pedestrian = table.row_agent_type[safe] == 1
    length = np.where(pedestrian, np.nan, length)
    width = np.where(pedestrian, np.nan, width)
    radii = disc_radius(length, width, config.geometry, config.pedestrian_radius)
    offsets = disc_offsets(table.psi[safe], length, config.geometry)
    f32 = lambda a: np.where(present[(...,) + (None,) * (a.ndim - 2)], a, 0.0).astype(np.float32)
    if scene_set.routes is not None:
        world, valid = scene_set.scene_paths(indices)
        s, n, w, _ = world.shape
        paths = paths_ahead(world.reshape(s * n, w, 2), states[..., :2].reshape(s * n, 2)).reshape(s, n, w, 2)
        path_mask = np.broadcast_to((valid & present)[..., None], (s, n, w)).copy()
    else:
        paths, path_mask = np.zeros(present.shape + (2, 2)), np.zeros(present.shape + (2,), bool)
    return {"states": f32(states), "u": f32(scene_set.control[safe]), "present": present, "radii": f32(radii),
            "offsets": f32(offsets), "paths": f32(paths), "path_mask": path_mask}


def _filter_one(u, states, present, radii, offsets, paths, path_mask, params: FilterParams,
                gamma: float) -> FilterResult:
    """Filter one scene with every gamma equal to ``gamma``, u_des = ``u``, the (multi-disc) rows and the paths."""
    return responsibility_filter(u, states, jnp.full(present.shape, gamma, u.dtype), present, radii, params,
                                 offsets=offsets, paths=paths, path_mask=path_mask)


def measure(scene_set, split: str = "test", config: ActivityConfig = ActivityConfig(),
            max_scenes: int = 0, seed: int = 0, progress: bool = True) -> dict:
    """Constraint activity of ``split`` per family (module docstring): a JSON-able dict keyed ``"kind@gain"``."""
    indices = scene_set.indices(split)
    if max_scenes and indices.size > max_scenes:
        indices = np.sort(np.random.default_rng(seed).choice(indices, max_scenes, replace=False))
    arrays = scene_arrays(scene_set, indices, config)
    n_agents = arrays["present"].shape[1]
    ii, jj = pair_indices(n_agents)
    out = {"split": split, "n_scenes": int(indices.size), "config": config.to_json()}
    for kind, gain in config.families:
        fparams = config.family_filter(kind, gain)

        @jax.jit
        def chunk_stats(states, u, present, radii, offsets, paths, path_mask, fparams=fparams):
            # The filter's own rows (resp_env.filter.binding_pairs: paths and weights as the solve below gets
            # them), evaluated at the recorded controls.
            gamma = jnp.full(present.shape, config.gamma, u.dtype)
            binds = jax.vmap(lambda *a: binding_pairs(FilterInputs(a[0], a[1], a[2], a[3], a[4], offsets=a[5], paths=a[6],
                                                                   path_mask=a[7]), fparams, config.tolerance, at=a[0]))(
                u, states, gamma, present, radii, offsets, paths, path_mask)
            pair_present = present[:, ii] & present[:, jj]
            near = pair_present & (jnp.linalg.norm(states[:, ii, :2] - states[:, jj, :2], axis=-1) <= config.pair_range)
            violated = near & binds
            result = jax.vmap(lambda *a: _filter_one(*a, fparams, config.gamma))(u, states, present, radii, offsets,
                                                                                  paths, path_mask)
            change = jnp.linalg.norm(result.u - u, axis=-1)
            # A scene the filter did not solve got the safe fallback (resp_env.filter): counted, never hidden.
            unsolved = present.any(-1) & ~result.diagnostics.converged
            return near.sum(), violated.sum(), violated.any(-1).sum(), present.sum(), \
                (present & (change > config.change_tol)).sum(), jnp.where(present, change**2, 0.0).sum(), unsolved.sum()

        totals = np.zeros(7)
        n = indices.size
        for start in tqdm(range(0, n, config.chunk), desc=f"{kind}@{gain:g}", disable=not progress):
            sl = slice(start, start + config.chunk)
            part = [arrays[k][sl] for k in ("states", "u", "present", "radii", "offsets", "paths", "path_mask")]
            pad = config.chunk - part[0].shape[0]
            if pad:  # one compiled shape: pad with empty scenes (no present agent counts)
                part = [np.concatenate([p, np.zeros((pad,) + p.shape[1:], p.dtype)]) for p in part]
            totals += np.array([float(v) for v in chunk_stats(*(jnp.asarray(p) for p in part))])
        pairs, violated, scenes_hit, agents, changed, sq, unconverged = totals
        out[f"{kind}@{gain:g}"] = {
            "kind": kind, "gain": gain, "pairs": int(pairs), "pair_violation": violated / max(pairs, 1),
            "scene_violation": scenes_hit / max(n, 1), "changed_controls": changed / max(agents, 1),
            "changed_mse": sq / max(agents, 1), "unconverged_scenes": int(unconverged),
        }
    return out


def format_activity(activity: dict) -> str:
    """A markdown table of ``measure``'s output."""
    title = (f"constraint activity on the {activity['split']} split ({activity['n_scenes']} scenes, geometry "
             f"{activity['config']['geometry']}, pairs within {activity['config']['pair_range']:g} m, "
             f"filter at gamma = {activity['config']['gamma']:g})")
    lines = [title, "",
             "| kind | gain | pairs | pairs violated (%) | scenes violated (%) | controls changed (%) | change MSE |",
             "|---|---|---|---|---|---|---|"]
    for v in activity.values():
        if isinstance(v, dict) and "kind" in v:
            lines.append(f"| {v['kind']} | {v['gain']:g} | {v['pairs']} | {100 * v['pair_violation']:.2f} | "
                         f"{100 * v['scene_violation']:.2f} | {100 * v['changed_controls']:.2f} | {v['changed_mse']:.4f} |")
    return "\n".join(lines) + "\n"
