"""The synthetic experiment end to end: train the MLP CVAE on corridor data, evaluate it, write the report.

Shared by ``resp train mlp``, ``resp eval mlp`` and ``resp demo`` (``training.cli.synthetic`` only parses flags).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax

from agents.mlp_cvae import MLPCVAE, MLPCVAEConfig
from training.data.corridor import CorridorDataset, generate_corridor, save_corridor, to_scene_samples
from training.synthetic.evaluate import EvalConfig, evaluate_synthetic
from training.losses import KLSchedule, make_elbo_loss
from training.synthetic.plots import write_figures
from training.run_folder import atomic_write_bytes, write_json
from training.progress import phase
from training.train import TrainConfig, TrainResult, train

from training.synthetic.defaults import (  # noqa: F401  (re-exported: the experiment's defaults, without JAX)
    DEFAULT_BATCH_SIZE,
    DEFAULT_BETA_MAX,
    DEFAULT_EPOCHS,
    DEFAULT_KL_WARMUP,
    DemoConfig,
)


def model_config_for(dataset: CorridorDataset, **overrides) -> MLPCVAEConfig:
    """An ``MLPCVAEConfig`` whose filter matches the one that made ``dataset`` (plus ``overrides``)."""
    values = {"filter": dataset.config.filter_params()}
    values.update(overrides)
    return MLPCVAEConfig(**values)


def kl_schedule_for(train_config: TrainConfig, n_train: int, kind: str = "linear", warmup: float = DEFAULT_KL_WARMUP,
                    beta_max: float = DEFAULT_BETA_MAX) -> KLSchedule:
    """The KL schedule with its warm-up given as a fraction of the run's steps."""
    if not 0.0 <= warmup <= 1.0:
        raise ValueError(f"KL warm-up must be a fraction in [0, 1]; got {warmup}")
    total = train_config.epochs * (n_train // train_config.batch_size)
    length = max(1, int(round(warmup * total)))
    start = length // 2 if kind == "sigmoid" else 0
    return KLSchedule(kind=kind, beta_max=beta_max, start=start, length=max(1, length // 8) if kind == "sigmoid" else length)


def train_mlp(
    dataset: CorridorDataset,
    run_dir: str | Path,
    model_config: MLPCVAEConfig,
    train_config: TrainConfig,
    schedule: KLSchedule,
    *,
    data_path: str | None = None,
    data_sha256: str | None = None,
    resume: bool = False,
) -> TrainResult:
    """Train an ``MLPCVAE`` on ``dataset`` into ``run_dir`` (config.json, metrics.jsonl, loss.png, model.*)."""
    samples = to_scene_samples(dataset)
    model = MLPCVAE(model_config, jax.random.PRNGKey(train_config.seed))
    run_info = {
        "kl_schedule": dataclasses.asdict(schedule),
        "data": {"path": data_path, "sha256": data_sha256, "n": len(dataset), "seed": dataset.seed,
                 "config": dataset.config.to_json()},
    }
    return train(model, make_elbo_loss(schedule), samples, train_config, run_dir, run_info=run_info, resume=resume)


def evaluate_to_folder(model, dataset: CorridorDataset, out_dir: str | Path, config: EvalConfig = EvalConfig(),
                       extra: dict | None = None, progress: bool = True) -> dict:
    """Evaluate ``model`` on ``dataset``; writes ``metrics.json`` and the Fig. 3 PNGs into ``out_dir``.

    ``metrics.json`` has ``gamma_w1_mean``, ``mode_mass``, ``u_w1``, ``wall_time_s`` (this evaluation's, unless
    ``extra`` overrides it with the whole run's) and the per-bin numbers.
    """
    started = time.perf_counter()
    out_dir = Path(out_dir)
    with phase("evaluate", progress):
        result = evaluate_synthetic(model, to_scene_samples(dataset), dataset.config.law_config(), config)
    with phase("plot Fig. 3", progress):
        figures = write_figures(result, out_dir, dataset.config.law_config())
    metrics = {**result.metrics, "latent": model.config.latent, "figures": figures,
               "eval_config": dataclasses.asdict(config), "wall_time_s": time.perf_counter() - started}
    metrics.update(extra or {})
    write_json(out_dir / "metrics.json", metrics)
    return metrics


TARGETS = {"gamma_w1_mean": 0.05, "mode_mass": (0.45, 0.55)}


def write_report(out_dir: str | Path, metrics: dict, title: str = "resp demo: the synthetic corridor experiment") -> Path:
    """``report.md``: headline numbers against the issue's targets, the per-bin table and the figures."""
    low, high = TARGETS["mode_mass"]
    masses = metrics["mode_mass"]
    ok_w1 = metrics["gamma_w1_mean"] <= TARGETS["gamma_w1_mean"]
    ok_mass = all(low <= m <= high for m in masses)
    lines = [
        f"# {title}", "",
        f"Latent: **{metrics['latent']}**; {metrics['n_scenes']} held-out scenes, {metrics['samples_per_scene']} samples "
        "of p(gamma | s) per scene. Ground truth: `resp_env.gamma_laws.corridor_bimodal`.", "",
        "| metric | value | target |", "| --- | --- | --- |",
        f"| mean W1(gamma_1) over bins (`gamma_w1_mean`) | {metrics['gamma_w1_mean']:.4f} | <= 0.05 "
        f"({'met' if ok_w1 else 'not met'}) |",
        f"| mode masses (`mode_mass`) | {masses[0]:.3f} / {masses[1]:.3f} | each in [0.45, 0.55] "
        f"({'met' if ok_mass else 'not met'}) |",
        f"| mean W1(u_x,1) over bins (`u_w1`, m/s^2) | {metrics['u_w1']:.4f} | reported |",
        f"| wall time (`wall_time_s`) | {metrics['wall_time_s']:.1f} s | |", "",
        "## Per bin of relative x-distance", "",
        "| dx (m) | scenes | W1(gamma_1) | mode 0 mass | mode 1 mass | W1(u_x,1) |", "| --- | --- | --- | --- | --- | --- |",
    ]
    for b in metrics["per_bin"]:
        lines.append(f"| {b['dx_low']:.1f}-{b['dx_high']:.1f} | {b['n_scenes']} | {b['gamma_w1']:.4f} | "
                     f"{b['mode_mass'][0]:.3f} | {b['mode_mass'][1]:.3f} | {b['u_w1']:.4f} |")
    lines += ["", "Mode 0: gamma_1 > 0.5 (agent 1 less responsible); mode 1: gamma_1 <= 0.5.", "",
              "## Figures (the paper's Fig. 3)", "", "![Fig. 3](fig3.png)", "",
              "(a) true density of gamma_1 vs relative x, (b) the model's samples, (c) agent 1's x-acceleration, "
              "ground truth (blue) vs sampled gamma through the filter (orange).", ""]
    if (Path(out_dir) / "loss.png").exists():
        lines += ["Training curves:", "", "![loss](loss.png)", ""]
    path = Path(out_dir) / "report.md"
    atomic_write_bytes(path, "\n".join(lines).encode())
    return path


def run_demo(out_dir: str | Path, config: DemoConfig = DemoConfig()) -> dict:
    """Generate corridor data, train the continuous CVAE, evaluate it, write report.md and metrics.json."""
    started = time.perf_counter()
    out_dir = Path(out_dir)
    train_set = generate_corridor(config.n_train, config.seed, progress=config.progress)
    test_set = generate_corridor(config.n_test, config.seed + 1, progress=config.progress)
    save_corridor(out_dir / "data" / "corridor_train.npz", train_set)
    save_corridor(out_dir / "data" / "corridor_test.npz", test_set)
    train_config = TrainConfig(epochs=config.epochs, batch_size=config.batch_size, seed=config.seed, progress=config.progress)
    schedule = kl_schedule_for(train_config, len(train_set))
    result = train_mlp(train_set, out_dir, model_config_for(train_set), train_config, schedule,
                       data_path=str(out_dir / "data" / "corridor_train.npz"))
    metrics = evaluate_to_folder(result.model, test_set, out_dir, EvalConfig(samples_per_scene=config.samples_per_scene),
                                 progress=config.progress)
    metrics["train_wall_time_s"] = result.wall_time_s
    metrics["wall_time_s"] = time.perf_counter() - started
    metrics["demo_config"] = dataclasses.asdict(config)
    write_json(out_dir / "metrics.json", metrics)
    write_report(out_dir, metrics)
    return metrics
