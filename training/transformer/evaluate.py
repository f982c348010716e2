"""Trajectory evaluation of transformer CVAE runs and the baselines (the paper's Table I, at 1 s and 3 s).

For every test scene: K autoregressive rollouts of each trained model (``training.transformer.rollout``), the "following
u_des" rollout for each desired policy, and the kinematic extrapolations (``training.transformer.baselines``); metrics from
``training.transformer.metrics``. Output: ``results.csv`` with columns exactly

    method, activation, desired, horizon_s, ade, ade_se, miss_rate, miss_rate_se, collision_rate, k, run, cbf_kind

(rates are fractions in [0, 1]; ``k = 1`` rows are the metric of one draw averaged over the K draws, ``k = K``
rows are best-of-K; ``run`` the run folder's name and ``cbf_kind`` its filter's constraint kind, so the rows of
several runs evaluated together tell apart; empty ``activation`` / ``desired`` / ``run`` / ``cbf_kind`` where not
applicable), ``results.md`` (a table like Table I) and ``eval.json`` (settings, seeds, scene counts).

Data: ``training.data.loading.load_split`` reads a scene cache split and, when a run uses a desired policy other
than the cache's, recomputes ``u_des`` from the stored desired context (``resp_env.desired``).
"""

from __future__ import annotations

import csv
import io
import time
from pathlib import Path

import jax
import numpy as np

from resp_env.desired import DESIRED_POLICIES
from resp_env.sample import SceneSample
from training.transformer.baselines import KINEMATIC_BASELINES, kinematic_prediction
from training.transformer.metrics import trajectory_metrics
from training.progress import phase
from training.transformer.rollout import (
    RolloutConfig,
    follow_desired,
    model_no_filter_policy,
    model_policy,
    rollout_batch,
)
from training.run_folder import atomic_write_bytes, write_json
from resp_env.desired import DesiredPolicy
from training.data.loading import cache_desired, load_split, with_desired
from agents.desired_model import is_learned
from training.transformer.train import load_transformer

CSV_COLUMNS = ("method", "activation", "desired", "horizon_s", "ade", "ade_se", "miss_rate", "miss_rate_se", "collision_rate", "k",
               "run", "cbf_kind")
HORIZONS_S = (1.0, 3.0)


def rollout_config(settings: dict, desired: DesiredPolicy) -> RolloutConfig:
    """How rollouts rebuild samples with the desired policy ``desired`` (a model's ``model.desired``, or a
    cache's ``cache_desired``), at the cache's recent window and step."""
    return RolloutConfig(desired=desired, recent_window=settings["recent_window"], dt=settings["dt"])


def _rows_for(
    method: str, activation: str, desired: str, pred: np.ndarray, samples: SceneSample, dt: float, run: str = "",
    cbf_kind: str = "",
) -> list[dict]:
    rows = []
    k_total = pred.shape[1]
    for horizon_s in HORIZONS_S:
        steps = int(round(horizon_s / dt))
        reductions = ("mean", "best") if k_total > 1 else ("mean",)
        for reduction in reductions:
            m = trajectory_metrics(
                pred, samples.future, samples.future_mask, samples.present, samples.radii, samples.states[..., :2],
                steps, reduction,
            )
            rows.append(dict(method=method, activation=activation, desired=desired, horizon_s=horizon_s, ade=m.ade,
                             ade_se=m.ade_se, miss_rate=m.miss_rate, miss_rate_se=m.miss_rate_se,
                             collision_rate=m.collision_rate, k=m.k, run=run, cbf_kind=cbf_kind))
    return rows


def find_runs(run: str | Path) -> list[Path]:
    """``run`` itself if it holds ``model.json``, else its subfolders that do (sorted)."""
    run = Path(run)
    if (run / "model.json").exists():
        return [run]
    runs = sorted(p for p in run.iterdir() if (p / "model.json").exists()) if run.is_dir() else []
    if not runs:
        raise FileNotFoundError(f"no trained transformer run (model.json) in {run} or its subfolders")
    return runs


def evaluate(
    runs: list[Path],
    cache: str | Path,
    out: str | Path,
    n_samples: int = 8,
    max_scenes: int = 0,
    seed: int = 0,
    baselines: bool = True,
    progress: bool = True,
    split: str = "test",
) -> list[dict]:
    """Evaluate models and baselines on the cache's ``split`` (``"test"``, or ``"all"`` for a model trained on
    another recording); write ``results.csv``, ``results.md``, ``eval.json``."""
    out = Path(out)
    with phase(f"load the {split} scenes", progress):
        base_samples, settings = load_split(cache, split, None, max_scenes, seed)
    dt = settings["dt"]
    horizon = int(round(max(HORIZONS_S) / dt))
    rows: list[dict] = []
    timings: dict[str, float] = {}
    models_desired: list[str] = []
    for run in runs:
        model = load_transformer(run)
        models_desired.append(model.config.desired)
        c, desired = model.config, model.desired  # the model acts with the desired policy it was trained with
        samples = with_desired(base_samples, desired)
        started = time.perf_counter()
        pred, _ = rollout_batch(
            model_policy(model), samples, jax.random.PRNGKey(seed), horizon, n_samples,
            rollout_config(settings, desired), progress=progress,
        )
        timings[str(run)] = time.perf_counter() - started
        method = "direct_u" if c.direct_u else "responsibility"
        named = dict(run=Path(run).name, cbf_kind="" if c.direct_u else model.filter_params.cbf.kind)
        rows += _rows_for(method, "" if c.direct_u else c.activation, c.desired, pred, samples, dt, **named)
        if not c.direct_u:  # the ablation: same weights, filter removed (its unconstrained optimum)
            pred_nf, _ = rollout_batch(
                model_no_filter_policy(model), samples, jax.random.PRNGKey(seed), horizon, n_samples,
                rollout_config(settings, desired), progress=progress,
            )
            rows += _rows_for("responsibility_no_filter", c.activation, c.desired, pred_nf, samples, dt, **named)
    if baselines:
        learned = sorted({m for m in models_desired if is_learned(m)})
        with phase("baselines (u_des and kinematic)", progress):
            rows += _baseline_rows(base_samples, settings, horizon, DESIRED_POLICIES + tuple(learned), cache)
    write_results(rows, out)
    write_json(out / "eval.json", {
        "runs": [str(r) for r in runs], "cache": str(cache), "n_samples": n_samples, "max_scenes": max_scenes,
        "seed": seed, "settings": settings, "rollout_seconds": timings,
        "miss_definition": "max displacement over the horizon > 1 m (the paper's; not INTERPRET's)",
    })
    return rows


def _baseline_rows(base_samples: SceneSample, settings: dict, horizon: int, desired_policies: tuple[str, ...],
                   cache: str | Path) -> list[dict]:
    dt, rows = settings["dt"], []
    for desired in desired_policies:
        policy = cache_desired(cache, desired)
        if policy.follows_path and base_samples.path is None:  # a cache without a map: no path to follow
            continue
        samples = base_samples if desired == settings["desired"] else with_desired(base_samples, policy)
        pred = follow_desired(samples, horizon, rollout_config(settings, policy))
        rows += _rows_for("u_des", "", desired, pred, samples, dt)
    for name in KINEMATIC_BASELINES:
        rows += _rows_for(name, "", "", kinematic_prediction(name, base_samples, horizon, dt), base_samples, dt)
    return rows


def write_results(rows: list[dict], out: Path) -> None:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (f"{row[k]:.6g}" if isinstance(row.get(k, ""), float) else row.get(k, "")) for k in CSV_COLUMNS})
    atomic_write_bytes(out / "results.csv", buffer.getvalue().encode())
    atomic_write_bytes(out / "results.md", markdown_table(rows).encode())


def _run_suffix(row: dict) -> str:
    """`` [RUN, KIND]`` for a model's row (either part where known), else nothing."""
    parts = [p for p in (row.get("run", ""), row.get("cbf_kind", "")) if p]
    return f" [{', '.join(parts)}]" if parts else ""


def _label(row: dict) -> str:
    if row["method"] == "responsibility":
        return f"responsibility, {row['activation']} (u_des: {row['desired']}){_run_suffix(row)}"
    if row["method"] == "responsibility_no_filter":
        return f"responsibility without filter, {row['activation']} (u_des: {row['desired']}){_run_suffix(row)}"
    if row["method"] == "direct_u":
        return f"Direct u prediction{_run_suffix(row)}"
    if row["method"] == "u_des":
        return f"Following u_des ({row['desired']})"
    return row["method"].replace("_", " ")


def markdown_table(rows: list[dict]) -> str:
    """One table per horizon: method, ADE (m) +- SE, miss rate (%) +- SE, collision rate (%), k."""
    lines = []
    for horizon_s in sorted({r["horizon_s"] for r in rows}):
        lines += [f"### Horizon {horizon_s:g} s", "",
                  "| Method | k | ADE (m) | Miss rate (%) | Collision rate (%) |", "|---|---|---|---|---|"]
        for r in (r for r in rows if r["horizon_s"] == horizon_s):
            lines.append(
                f"| {_label(r)} | {r['k']} | {r['ade']:.3f} ± {r['ade_se']:.2e} | "
                f"{100 * r['miss_rate']:.2f} ± {100 * r['miss_rate_se']:.2f} | {100 * r['collision_rate']:.2f} |"
            )
        lines.append("")
    lines.append("k = 1: one draw, averaged over the K draws; k = K: best-of-K. Miss: max displacement > 1 m "
                 "(the paper's definition, not INTERPRET's).")
    return "\n".join(lines) + "\n"


def read_results(path: str | Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


__all__ = ["CSV_COLUMNS", "evaluate", "find_runs", "markdown_table", "read_results"]
