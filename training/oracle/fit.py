"""The oracle: gamma fitted per scene to the recorded controls, the best any encoder can do for a formulation
(desired policy, CBF, objective). ``resp eval oracle``.

For each scene, ``log gamma (N,)`` minimises the mean squared error between the filter's output
``u = proj(u_des; x, gamma)`` (``resp_env.filter.batched_filter``, the project's own filter, re-solve on; float64
re-solves when JAX runs with x64, which ``run_oracle`` turns on) and the recorded controls of the scene's present
agents. Projected Adam on log gamma within ``log_gamma_range``, ``steps`` steps, from two starts (gamma = 1
everywhere, and log gamma drawn uniformly in the range); each scene keeps the better start. All scenes are
fitted at once (one batch, one compile).

Scenes: ``max_scenes`` random scenes of the split plus the pair scenes of every labelled conflict of the split
(``training.oracle.conflicts``) at each lead 1-4 s.

References (MSE pooled over present agents' control components):

- ``explained_vs_desired``: ``1 - MSE(fit) / MSE(clip(u_des))`` (u_des clipped into the filter's box, what the
  filter returns when nothing binds and gamma is at its upper bound);
- ``explained_vs_gain_only``: ``1 - MSE(fit) / MSE(gain-only fit)``, where the gain-only fit is the same fit
  with no pair rows (every agent filtered alone: ``u_i = clip(gamma_i / (gamma_i + beta1) udes_i)``, whose
  optimum has the closed form ``gain_only_closed_form``).
  A positive value says the constraint explains something a per-agent gain on u_des does not.

Each at ``all`` (every fitted scene) and ``binding`` (scenes where a present pair row binds at the fitted gamma,
``FilterDiagnostics.active_pairs``). ``binding_fraction``: share of fitted scenes with a binding row, and of
conflict pair scenes (all leads) whose yielder-passer row binds. ``yield``: per lead and over the 1-4 s window,
``P(gamma_yielder < gamma_passer)`` of the oracle gamma (``auc_oracle``) next to the constant-velocity-arrival
heuristic on the same pairs (``training.oracle.yield_eval.score_with_truth``: on a synthetic dataset also against the
true gammas, ``auc_oracle_vs_true`` and the ``truth_decisive`` pairs); ``yield_binding_pairs``: the same AUC over the
pair scenes whose yielder-passer row binds (all leads pooled), where the row itself identifies gamma.
``convergence``: the loss change over the last ``tail`` steps, the disagreement between the two starts, and the
filter's re-solves, fallbacks and unconverged solves at the fit.

Objectives (``OBJECTIVES``): ``"paper"`` (beta1 = 0.1: gamma also shrinks u_des, so it can act as a per-agent gain),
``"along_track"`` (the same, on the part of u_des along the velocity only) and ``"constraint_only"`` (beta1 = 1e-6
with the filter's scale-free weights and the convexity margin at 1e-6: ``u = clip(u_des)`` to within 1e-3 wherever
no row binds, so gamma acts only through binding rows; log gamma in [1e-3, 1e3], whose 1e6 weight ratio is what
float32 solves reliably). There an agent in no binding row has no identified gamma: it is reported as gamma = 1
(ties in the AUC).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from resp_env.cbf import CBFParams, pair_indices
from resp_env.cbf_kinds import gain_of, with_gain
from resp_env.filter import CONSTRAINT_ONLY_SETTING, FilterParams, batched_filter
from training.oracle.conflicts import ConflictRules

from resp_env.names import OBJECTIVES  # the one spelling of the names
from resp_env.names import parse_kind_gain
from training.progress import progress_bar
from training.oracle.conflicts import pair_samples, yield_conflicts
from training.data.scenes import concatenate_samples
from training.data.loading import cache_desired, cache_settings, with_desired
from training.data.synthetic_intersection import true_gamma_table
from training.oracle.yield_eval import YieldConfig, auc, score_with_truth
from training.run_folder import new_figure, save_figure
from training.oracle.yield_eval import lead_keys
from training.data.loading import load_split
from training.oracle.calibrate import calibrate
from training.run_folder import write_json
from training.data.cache import load_scene_set
from training.run_folder import atomic_write_bytes


ORACLE_CBF = CBFParams(kind="collision_cone_horizon", alpha=1.0, margin=0.05, horizon_s=3.0)
ORACLE_CONSTRAINT_ONLY_BETA1 = CONSTRAINT_ONLY_SETTING  # with gamma_margin as small: u = clip(u_des) within 1e-3 unbound


def oracle_filter(cbf: CBFParams = ORACLE_CBF, objective: str = "paper") -> FilterParams:
    """The oracle's filter of one formulation: the paper's (``FilterParams`` defaults) or the constraint-only one
    (``beta1 = gamma_margin = 1e-6``, module docstring), with the rows of ``cbf``."""
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r}; choose one of {', '.join(OBJECTIVES)}")
    return FilterParams(cbf=cbf).with_objective(objective)


# Flat fields of the OracleConfig saved before it held the filter spec (config.json of earlier versions).
_LEGACY_FIELDS = ("cbf_kind", "cbf_gain", "cbf_margin", "horizon_s", "objective")


@dataclasses.dataclass(frozen=True)
class OracleConfig:
    """Settings of one oracle measurement (recorded in ``config.json`` and ``oracle.json``).

    ``filter``: the whole filter spec (``oracle_filter``: its objective and CBF rows); ``radius_scale`` scales
    every disc radius before the rows are built (``training.oracle.calibrate``)."""

    desired: str | None = None  # None: the cache's policy
    filter: FilterParams = oracle_filter()
    radius_scale: float = 1.0
    max_scenes: int = 400
    split: str = "test"
    steps: int = 200
    learning_rate: float = 0.2
    tail: int = 20
    seed: int = 0
    float64_resolve: bool = True
    rules: ConflictRules = ConflictRules()

    def __post_init__(self) -> None:
        if not isinstance(self.filter, FilterParams):
            raise ValueError(f"OracleConfig.filter must be a FilterParams, got {type(self.filter).__name__}")
        if self.steps < self.tail + 1 or self.max_scenes < 0:
            raise ValueError(f"steps must exceed tail ({self.tail}) and max_scenes be >= 0")

    @property
    def objective(self) -> str:
        return self.filter.objective

    @property
    def log_gamma_range(self) -> tuple[float, float]:
        return (math.log(1e-3), math.log(1e3)) if self.objective == "constraint_only" else (math.log(1e-4), math.log(1e4))

    def filter_params(self) -> FilterParams:
        return self.filter

    def to_json(self) -> dict:
        """JSON-able: every field, ``filter`` as ``FilterParams.to_dict``, ``rules`` as a dict."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return values | {"filter": self.filter.to_dict(), "rules": dataclasses.asdict(self.rules)}

    @classmethod
    def from_json(cls, values: dict) -> "OracleConfig":
        """Inverse of ``to_json``; a config saved before it held the filter spec (flat ``cbf_kind``, ``cbf_gain``,
        ``cbf_margin``, ``horizon_s``, ``objective``) gets the filter those fields made."""
        values = dict(values)
        if any(name in values for name in _LEGACY_FIELDS):
            legacy = {name: values.pop(name) for name in _LEGACY_FIELDS if name in values}
            cbf = dataclasses.replace(ORACLE_CBF, kind=legacy.get("cbf_kind", ORACLE_CBF.kind),
                                      margin=legacy.get("cbf_margin", ORACLE_CBF.margin),
                                      horizon_s=legacy.get("horizon_s", ORACLE_CBF.horizon_s))
            values["filter"] = oracle_filter(with_gain(cbf, legacy.get("cbf_gain", 1.0)),
                                             legacy.get("objective", "paper"))
        elif isinstance(values.get("filter"), dict):
            values["filter"] = FilterParams.from_dict(values["filter"])
        if isinstance(values.get("rules"), dict):
            values["rules"] = ConflictRules(**values["rules"])
        values.pop("cache", None)  # run_oracle's config.json adds the cache path
        return cls(**values)


def parse_cbf(text: str) -> tuple[str, float]:
    """``--cbf``: ``"distance@4"`` -> ``("distance", 4.0)`` (``resp_env.names.parse_kind_gain``; no gain: 1)."""

    return parse_kind_gain(text, "--cbf")


# --- the fit -----------------------------------------------------------------------------------------------------


def _scene_loss(u, u_rec, present):
    """Mean squared control error over a scene's present agents: ``u, u_rec (N, 2)``, ``present (N,)``."""
    sq = jnp.where(present[:, None], (u - u_rec) ** 2, 0.0)
    return jnp.sum(sq) / jnp.maximum(2.0 * jnp.sum(present), 1.0)


class FitResult(NamedTuple):
    """``log_gamma (B, N)`` of the better start per scene; ``final (S, B)`` final loss per start; ``history
    (steps + 1, S, B)`` loss before each step and at the end; ``starts_log_gamma (S, B, N)`` every start's end
    point; at ``log_gamma``: ``u (B, N, 2)`` the filter's output, ``active (B, P)`` binding rows, ``fallback,
    resolved, converged (B,)``."""

    log_gamma: np.ndarray
    final: np.ndarray
    history: np.ndarray
    starts_log_gamma: np.ndarray
    u: np.ndarray
    active: np.ndarray
    fallback: np.ndarray
    resolved: np.ndarray
    converged: np.ndarray


BUCKET = 32  # scenes are padded (absent agents) to a multiple of this: fits of similar size share one compile


@functools.partial(jax.jit, static_argnames=("params", "learning_rate", "lo", "hi"))
def _fit_step(log_g, opt_state, data, params: FilterParams, learning_rate: float, lo: float, hi: float):
    """One projected Adam step on ``log_g (B, N)``; also the loss per scene and the filter's output before it."""
    u_des, states, u_rec, present, radii, paths, path_mask = data

    def total(g):
        out = batched_filter(u_des, states, jnp.exp(g), present, radii, params, paths=paths, path_mask=path_mask)
        per_scene = jax.vmap(_scene_loss)(out.u, u_rec, present)
        return jnp.sum(per_scene), (per_scene, out)

    (_, (per_scene, out)), grad = jax.value_and_grad(total, has_aux=True)(log_g)
    grad = jnp.where(present, jnp.nan_to_num(grad), 0.0)
    updates, opt_state = optax.adam(learning_rate).update(grad, opt_state)
    d = out.diagnostics
    return jnp.clip(log_g + updates, lo, hi), opt_state, per_scene, (out.u, d.active_pairs, d.fallback, d.resolved,
                                                                      d.converged)


def fit_gamma(u_des, states, u_rec, present, radii, params: FilterParams, log_range, starts, steps: int,
              learning_rate: float, progress: bool = False, desc: str = "oracle fit", paths=None,
              path_mask=None) -> FitResult:
    """Projected Adam on ``log gamma`` per scene, from each start, all scenes and starts in one batch (one
    compile, shared by fits of the same settings and padded size; the last evaluation reuses the step); each
    scene keeps its better start.

    Shapes: ``u_des, u_rec (B, N, 2)``, ``states (B, N, 4)``, ``present, radii (B, N)``, ``starts (S, B, N)``;
    optional ``paths (B, N, W, 2)`` with ``path_mask (B, N, W)``, the paths ahead the filter gets (the
    ``conflict_point`` kind's crossing rows; without them that kind is its braking backstop).
    """

    lo, hi = (float(v) for v in log_range)
    n_starts, n_scenes = starts.shape[:2]
    total = n_starts * n_scenes
    padded = -(-total // BUCKET) * BUCKET

    def pad(x, fill=0):
        return jnp.asarray(np.concatenate([x, np.full((padded - total,) + x.shape[1:], fill, x.dtype)]))

    def tile(x, fill=0):
        x = np.asarray(x)
        return pad(np.broadcast_to(x, (n_starts,) + x.shape).reshape((-1,) + x.shape[1:]), fill)

    data = (tile(u_des), tile(states), tile(u_rec), tile(present, False), tile(radii, 1),
            None if paths is None else tile(paths), None if path_mask is None else tile(path_mask, False))
    log_g = pad(np.asarray(starts, np.asarray(u_des).dtype).reshape((-1,) + starts.shape[2:]))
    opt_state = optax.adam(learning_rate).init(log_g)
    history = []
    for _ in progress_bar(range(steps + 1), desc=desc, disable=not progress):
        new_log_g, new_state, per_scene, outputs = _fit_step(log_g, opt_state, data, params, learning_rate, lo, hi)
        history.append(np.asarray(per_scene)[:total].reshape(n_starts, n_scenes))
        if len(history) <= steps:
            log_g, opt_state = new_log_g, new_state
    final = history[-1]
    best = np.argmin(final, axis=0)

    def pick(a):
        a = np.asarray(a)[:total]
        return a.reshape((n_starts, n_scenes) + a.shape[1:])[best, np.arange(n_scenes)]

    all_log_g = np.asarray(log_g)[:total].reshape(starts.shape)
    return FitResult(all_log_g[best, np.arange(n_scenes)], final, np.stack(history), all_log_g,
                     *(pick(a) for a in outputs))


def gain_only_closed_form(u_des, u_rec, beta1: float, log_range) -> np.ndarray:
    """The exact optimum of the gain-only fit without the box, under the paper's objective: per agent the shrink factor
    ``s = <u_rec, udes> / |udes|^2`` clipped to what ``log_range`` allows, as ``log gamma = log(beta1 s / (1 - s))``.
    Shapes ``(..., 2) -> (...)``."""
    u_des, u_rec = np.asarray(u_des, np.float64), np.asarray(u_rec, np.float64)
    lo, hi = (np.exp(v) / (np.exp(v) + beta1) for v in log_range)
    norm = np.sum(u_des**2, -1)
    s = np.where(norm > 0, np.sum(u_rec * u_des, -1) / np.where(norm > 0, norm, 1.0), hi)
    s = np.clip(s, lo, hi)
    return np.clip(np.log(beta1 * s / (1.0 - s)), *log_range)


def _starts(shape, log_range, seed: int) -> np.ndarray:
    """Two starts ``(2, *shape)``: gamma = 1, and log gamma uniform in the range."""
    rng = np.random.default_rng(seed)
    return np.stack([np.zeros(shape), rng.uniform(*log_range, size=shape)]).astype(np.float32)


def _mse(u, u_rec, present, mask) -> float:
    sel = present & mask[:, None]
    if not sel.any():
        return float("nan")
    return float(np.mean((np.asarray(u, np.float64)[sel] - np.asarray(u_rec, np.float64)[sel]) ** 2))


def _explained(mse_fit: float, mse_ref: float) -> float:
    return float(1.0 - mse_fit / mse_ref) if np.isfinite(mse_fit) and np.isfinite(mse_ref) and mse_ref > 0 else float("nan")


def _pair_row(n_agents: int, a: int, b: int) -> int:
    ii, jj = pair_indices(n_agents)
    i, j = min(a, b), max(a, b)
    return int(np.flatnonzero((ii == i) & (jj == j))[0])


def _null(value):
    if isinstance(value, dict):
        return {k: _null(v) for k, v in value.items()}
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def oracle(scene_set, config: OracleConfig = OracleConfig(), progress: bool = False) -> dict:
    """``oracle.json``'s content for one formulation on ``scene_set`` (module docstring)."""

    started = time.perf_counter()
    split = None if config.split == "all" else config.split
    yield_config = YieldConfig(rules=config.rules, seed=config.seed)
    labels = yield_conflicts(scene_set, yield_config.rules, split)
    pool = scene_set.indices(split)
    rng = np.random.default_rng(config.seed)
    random_idx = np.sort(rng.choice(pool, min(config.max_scenes, pool.size), replace=False))
    parts = [scene_set.samples(indices=random_idx)] if random_idx.size else []
    groups = [("random", None, len(random_idx))]
    for lead in yield_config.leads_s:
        pairs = pair_samples(scene_set, labels.conflicts, lead, split)
        if len(pairs.keep):
            parts.append(pairs.samples)
        groups.append((lead, pairs, len(pairs.keep)))
    if not parts:
        raise ValueError("no scene to fit: the split is empty")
    samples = concatenate_samples(parts)
    settings = cache_settings(scene_set.metadata)
    desired = config.desired or settings["desired"]
    if desired != settings["desired"]:
        # A learned desired model is stored in float32: load and apply it with x64 off (run_oracle turns x64 on).
        x64 = bool(jax.config.jax_enable_x64)
        jax.config.update("jax_enable_x64", False)
        try:
            samples = with_desired(samples, cache_desired(scene_set, desired))
        finally:
            jax.config.update("jax_enable_x64", x64)
    if config.radius_scale != 1.0:
        samples = dataclasses.replace(samples, radii=np.asarray(samples.radii) * np.float32(config.radius_scale))
    params = config.filter_params()
    log_range = config.log_gamma_range
    present = np.asarray(samples.present)
    u_rec = np.asarray(samples.u)
    u_des = np.asarray(samples.u_des)
    n_scenes, n_agents = present.shape
    starts = _starts((n_scenes, n_agents), log_range, config.seed)

    # The scene paths go to the filter (the conflict_point kind's crossing rows; the other kinds ignore them).
    fit = fit_gamma(u_des, samples.states, u_rec, present, samples.radii, params, log_range, starts, config.steps,
                    config.learning_rate, progress, "oracle fit", paths=samples.path, path_mask=samples.path_mask)
    log_g, final, history, all_log_g, u_fit = fit.log_gamma, fit.final, fit.history, fit.starts_log_gamma, fit.u
    active = fit.active
    binding = active.any(-1)
    if config.objective == "constraint_only":
        # Gamma of an agent in no binding row changes nothing: unidentified, reported as the neutral gamma = 1
        # (so it ties in the yield AUC instead of keeping whatever start won).
        ii, jj = pair_indices(n_agents)
        in_row = np.zeros((n_scenes, n_agents), bool)
        np.logical_or.at(in_row, (slice(None), ii), active)
        np.logical_or.at(in_row, (slice(None), jj), active)
        log_g = np.where(in_row, log_g, 0.0)

    # Gain only: the same fit with every agent filtered alone (no pair rows).
    flat = lambda a: np.asarray(a).reshape((n_scenes * n_agents, 1) + np.asarray(a).shape[2:])  # noqa: E731
    gain = fit_gamma(flat(u_des), flat(samples.states), flat(u_rec), flat(present), flat(samples.radii), params,
                     log_range, starts.reshape(2, -1, 1), config.steps, config.learning_rate, progress, "gain-only fit")
    u_gain = gain.u.reshape(u_des.shape)
    u_clip = np.clip(u_des, -params.u_max, params.u_max)

    every = np.ones(n_scenes, bool)
    mse = {name: {"all": _mse(u, u_rec, present, every), "binding": _mse(u, u_rec, present, binding)}
           for name, u in (("fit", u_fit), ("desired", u_clip), ("gain_only", u_gain))}

    # Yield: the oracle gamma of the yielder and the passer in each pair scene.
    gamma = np.exp(log_g)
    per_lead, pair_binding, pair_gamma, offset = {}, [], [], len(random_idx)
    for lead, pairs, count in groups[1:]:
        rows = np.arange(offset, offset + count)
        g = np.stack([gamma[rows, pairs.slots[:, 0]], gamma[rows, pairs.slots[:, 1]]], -1).reshape(-1, 2)
        per_lead[lead] = {"keep": pairs.keep, "arrivals": pairs.arrivals, "n_built": pairs.n_built,
                          "gamma": {"oracle": g}}
        pair_binding += [bool(active[r, _pair_row(n_agents, *pairs.slots[k])]) for k, r in enumerate(rows)]
        pair_gamma.append(g)
        offset += count
    yield_report = score_with_truth(per_lead, labels, true_gamma_table(scene_set.table), yield_config, ("oracle",))
    # Where the yielder-passer row binds, gamma is identified by the row itself: the AUC there (all leads pooled)
    # tells a formulation that identifies few pairs from one that identifies them wrongly.
    pooled = np.concatenate(pair_gamma) if pair_gamma else np.zeros((0, 2))
    bound = np.asarray(pair_binding, bool)
    yield_binding = {"n_pairs": int(bound.sum()),
                     "auc_oracle": auc(pooled[bound, 0], pooled[bound, 1]) if bound.any() else float("nan")}

    best = np.minimum(final[0], final[1])
    gap = np.abs(final[0] - final[1]) / np.maximum(best, 1e-12)
    log_gap = np.abs(all_log_g[0] - all_log_g[1])[present]
    tail = history[-config.tail - 1]
    best_tail = tail[np.argmin(final, 0), np.arange(n_scenes)]
    report = {
        "explained_vs_desired": {k: _explained(mse["fit"][k], mse["desired"][k]) for k in ("all", "binding")},
        "explained_vs_gain_only": {k: _explained(mse["fit"][k], mse["gain_only"][k]) for k in ("all", "binding")},
        "binding_fraction": {"scenes": float(binding.mean()),
                             "conflict_pairs": float(np.mean(pair_binding)) if pair_binding else float("nan")},
        "yield": yield_report,
        "yield_binding_pairs": yield_binding,
        "convergence": {
            "steps": config.steps,
            "loss_change_last_steps": float(np.median((best_tail - best) / np.maximum(best_tail, 1e-12))),
            "loss_change_last_steps_p95": float(np.percentile((best_tail - best) / np.maximum(best_tail, 1e-12), 95)),
            "tail_steps": config.tail,
            "start_loss_gap_median": float(np.median(gap)),
            "start_loss_gap_over_1pct": float(np.mean(gap > 0.01)),
            "start_log_gamma_gap_median": float(np.median(log_gap)) if log_gap.size else float("nan"),
            "fallbacks": int(fit.fallback.sum()),
            "resolved": int(fit.resolved.sum()),
            "unconverged": int((~fit.converged).sum()),
            "gamma_at_bound": float(np.mean((np.abs(log_g - log_range[0]) < 1e-3) | (np.abs(log_g - log_range[1]) < 1e-3),
                                            where=present)),
        },
        "mse": mse,
        "n_scenes": {"total": int(n_scenes), "random": int(len(random_idx)), "binding": int(binding.sum()),
                     "pair_scenes": int(n_scenes - len(random_idx))},
        "labels": labels.to_json(),
        # cbf_kind, cbf_gain, objective: the formulation at a glance (the tables and titles), beside the spec.
        "settings": config.to_json() | {"desired": desired, "log_gamma_range": list(log_range),
                                        "cbf_kind": params.cbf.kind, "cbf_gain": gain_of(params.cbf),
                                        "objective": params.objective, "beta1": params.beta1,
                                        "x64": bool(jax.config.jax_enable_x64)},
        "seconds": time.perf_counter() - started,
    }
    return _null(report)


# --- outputs -----------------------------------------------------------------------------------------------------

TABLE_HEADER = ("| desired | CBF | objective | explained vs u_des (all / binding) | vs gain only (all / binding) "
                "| binding scenes / conflict pairs | AUC 1 s | AUC 2 s | AUC 4 s | AUC window 1-4 s | heuristic 4 s "
                "| heuristic window | pairs 4 s / window | scenes |")


def _f(value, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def table_row(report: dict) -> str:
    """One markdown row of the oracle table for an ``oracle.json``."""
    s, y = report["settings"], report["yield"]
    desired = s["desired"]
    if desired.startswith("learned:"):
        desired = "learned:" + desired.rstrip("/").rsplit("/", 1)[-1]
    lead = lambda k, key="auc_oracle": _f(y.get(k, {}).get(key))  # noqa: E731
    e, g, b = report["explained_vs_desired"], report["explained_vs_gain_only"], report["binding_fraction"]
    return (f"| {desired} | {s['cbf_kind']}@{s['cbf_gain']:g} | {s['objective']} | {_f(e['all'])} / {_f(e['binding'])} "
            f"| {_f(g['all'])} / {_f(g['binding'])} | {_f(b['scenes'], 3)} / {_f(b['conflict_pairs'], 3)} "
            f"| {lead('1')} | {lead('2')} | {lead('4')} | {lead('window_1_4')} | {lead('4', 'auc_cv_arrival')} "
            f"| {lead('window_1_4', 'auc_cv_arrival')} | {y.get('4', {}).get('n_pairs', 0)} / "
            f"{y.get('window_1_4', {}).get('n_pairs', 0)} | {report['n_scenes']['total']} |")


def markdown_table(reports: list[dict]) -> str:
    """The oracle table of several ``oracle.json`` contents."""
    sep = "|" + "---|" * (TABLE_HEADER.count("|") - 1)
    return "\n".join([TABLE_HEADER, sep] + [table_row(r) for r in reports]) + "\n"


def plot_oracle(report: dict, path) -> None:
    """Explained shares (left) and the yield AUC per lead and in the window, oracle against the heuristic (right)."""

    fig, (left, right) = new_figure(1, 2, figsize=(10, 3.8))
    names = ["vs u_des", "vs gain only"]
    for sub, off in (("all", -0.2), ("binding", 0.2)):
        vals = [report["explained_vs_desired"][sub], report["explained_vs_gain_only"][sub]]
        left.bar(np.arange(2) + off, [np.nan if v is None else v for v in vals], width=0.4, label=f"{sub} scenes")
    left.axhline(0, color="k", lw=0.8)
    left.set_xticks(range(2), names)
    left.set_ylabel("control error explained (1 - MSE fit / MSE ref)")
    left.legend()
    y = report["yield"]
    leads = lead_keys(y)
    for key, label in (("auc_oracle", "oracle gamma"), ("auc_cv_arrival", "CV-arrival heuristic")):
        vals = [y[f"{lead:g}"][key] for lead in leads]
        line, = right.plot(leads, [np.nan if v is None else v for v in vals], marker="o", label=label)
        w = y.get("window_1_4", {}).get(key)
        if w is not None:
            right.axhline(w, color=line.get_color(), ls="--", lw=1, label=f"{label}, window 1-4 s")
    right.axhline(0.5, color="gray", lw=0.8)
    right.set_ylim(0, 1)
    right.set_xlabel("lead before t_pass (s)")
    right.set_ylabel("AUC P(gamma_yielder < gamma_passer)")
    right.legend(fontsize=7)
    s = report["settings"]
    fig.suptitle(f"oracle: {s['desired'].rsplit('/', 1)[-1]}, {s['cbf_kind']}@{s['cbf_gain']:g}, {s['objective']}")
    fig.tight_layout()
    save_figure(fig, path)


def _calibrated(cache, config: OracleConfig, out, progress: bool, max_scenes: int = 3000) -> OracleConfig:
    """``config`` with the rows calibrated on the cache's train split (``training.oracle.calibrate``);
    ``calibration.json`` records the grid."""

    samples, _ = load_split(cache, "train", None, max_scenes, config.seed)
    best, table = calibrate(samples, progress=progress)
    write_json(out / "calibration.json", {"chosen": best.to_json(), "grid": table,
                                          "train_scenes": int(samples.present.shape[0])})
    calibrated = dataclasses.replace(config.filter, cbf=best.cbf)
    return dataclasses.replace(config, filter=calibrated, radius_scale=best.radius_scale)


def run_oracle(cache, out, config: OracleConfig = OracleConfig(), progress: bool = True,
               calibrate_on_train: bool = False) -> dict:
    """``resp eval oracle``: fit, then write ``config.json`` (settings and seed, first), ``oracle.json``,
    ``oracle.md`` and ``oracle.png`` into ``out`` (``calibrate_on_train``: rows from ``_calibrated`` first)."""
    from pathlib import Path

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if calibrate_on_train:
        config = _calibrated(cache, config, out, progress)
    if config.float64_resolve:
        jax.config.update("jax_enable_x64", True)  # float64 re-solves of failed float32 solves
    write_json(out / "config.json", config.to_json() | {"cache": str(cache)})
    report = oracle(load_scene_set(cache), config, progress) | {"cache": str(cache)}
    write_json(out / "oracle.json", report)
    atomic_write_bytes(out / "oracle.md", markdown_table([report]).encode())
    plot_oracle(report, out / "oracle.png")
    return report
