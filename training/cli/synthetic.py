"""CLI of the synthetic experiment: ``resp data corridor``, ``resp train mlp``, ``resp eval mlp``, ``resp demo``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from resp_env.names import ACTIVATIONS, DEFAULT_SOLVER, SOLVERS
from training.cli.outputs import add_overwrite_flag, output_dir, output_file


def _data_corridor(args: argparse.Namespace) -> int:
    from resp_env.filter import FilterParams
    from training.data.corridor import CorridorDataConfig, generate_corridor, save_corridor

    output_file(args.out, overwrite=args.overwrite, suffix=".npz")
    config = CorridorDataConfig(filter=FilterParams(solver=args.solver), chunk=args.chunk)
    dataset = generate_corridor(args.n, args.seed, config)
    path = save_corridor(args.out, dataset)
    print(f"wrote {len(dataset)} corridor scenes to {path} (seed {args.seed}; pair constraint active in "
          f"{dataset['active'].mean():.0%}, solver converged in {dataset['converged'].mean():.1%})")
    return 0


def _train_mlp(args: argparse.Namespace) -> int:
    from training.data.corridor import load_corridor
    from training.synthetic.experiment import (
        DEFAULT_EPOCHS, evaluate_to_folder, kl_schedule_for, model_config_for, train_mlp,
    )
    from training.synthetic.evaluate import EvalConfig
    from training.run_folder import file_sha256
    from training.train import TrainConfig, describe

    output_dir(args.out, overwrite=args.overwrite, resume=args.resume)
    dataset = load_corridor(args.data)
    eval_set = load_corridor(args.eval_data) if args.eval_data is not None else None
    overrides = {"latent": args.latent, "gamma_activation": args.activation, "sigma_mode": args.sigma_mode,
                 "hidden_width": args.hidden_width, "hidden_layers": args.hidden_layers, "latent_size": args.latent_size}
    if args.sigma is not None:
        overrides["sigma"] = args.sigma
    model_config = model_config_for(dataset, **overrides)
    epochs = args.epochs if args.epochs is not None else DEFAULT_EPOCHS[args.latent]
    train_config = TrainConfig(epochs=epochs, batch_size=args.batch_size, learning_rate=args.lr, seed=args.seed,
                               max_bad_steps=args.max_bad_steps)
    schedule = kl_schedule_for(train_config, len(dataset), args.kl_schedule, args.kl_warmup, args.beta_max)
    result = train_mlp(dataset, args.out, model_config, train_config, schedule, data_path=str(Path(args.data).resolve()),
                       data_sha256=file_sha256(args.data), resume=args.resume)
    print(f"trained {result.steps} steps into {result.run_dir}: {describe(result)}")
    if eval_set is not None:
        metrics = evaluate_to_folder(result.model, eval_set, args.out, EvalConfig(seed=args.seed))
        print(json.dumps({k: metrics[k] for k in ("gamma_w1_mean", "mode_mass", "u_w1", "wall_time_s")}))
    return 0


def _eval_mlp(args: argparse.Namespace) -> int:
    from agents.checkpoint import load_model
    from training.data.corridor import load_corridor
    from training.synthetic.evaluate import EvalConfig
    from training.synthetic.experiment import evaluate_to_folder, write_report

    model_path = Path(args.model)
    if model_path.is_dir():
        model_path = model_path / "model"
    out = Path(args.out) if args.out is not None else model_path.parent
    # Without --out the outputs go into the model's run folder: only earlier evaluation outputs count as work there.
    output_dir(out, overwrite=args.overwrite, outputs=None if args.out is not None else EVAL_OUTPUTS)
    model = load_model(model_path)
    dataset = load_corridor(args.data)
    config = EvalConfig(n_bins=args.bins, samples_per_scene=args.samples_per_scene, seed=args.seed)
    metrics = evaluate_to_folder(model, dataset, out, config, {"model": str(model_path)})
    write_report(out, metrics, title=f"resp eval mlp: {model_path}")
    print(json.dumps({k: metrics[k] for k in ("gamma_w1_mean", "mode_mass", "u_w1", "wall_time_s")}))
    print(f"wrote {out / 'metrics.json'} and {out / 'report.md'}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from training.synthetic.experiment import run_demo
    from training.synthetic.defaults import DemoConfig

    output_dir(args.out, overwrite=args.overwrite)
    config = DemoConfig(n_train=args.n_train, n_test=args.n_test, epochs=args.epochs, seed=args.seed)
    metrics = run_demo(args.out, config)
    print(json.dumps({k: metrics[k] for k in ("gamma_w1_mean", "mode_mass", "u_w1", "wall_time_s")}))
    print(f"report: {Path(args.out) / 'report.md'}")
    return 0


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


EVAL_OUTPUTS = ("metrics.json", "report.md", "fig3.png", "fig3a_true_gamma.png", "fig3b_estimated_gamma.png",
                "fig3c_u_x1.png")


def register(cli) -> None:
    from training.synthetic.defaults import DEFAULT_BATCH_SIZE, DEFAULT_BETA_MAX, DEFAULT_KL_WARMUP, DemoConfig

    p = cli.command("data", "corridor")
    p.add_argument("--n", type=_positive_int, required=True, help="number of scenes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True, help="output .npz path")
    p.add_argument("--solver", choices=SOLVERS, default=DEFAULT_SOLVER, help="filter solver")
    p.add_argument("--chunk", type=_positive_int, default=2048, help="scenes per batched filter call")
    add_overwrite_flag(p)
    p.set_defaults(func=_data_corridor)

    p = cli.command("train", "mlp")
    p.add_argument("--data", type=Path, required=True, help="corridor .npz from `resp data corridor`")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--latent", choices=("continuous", "discrete"), default="continuous")
    p.add_argument("--epochs", type=_positive_int, default=None, help="default: 40 continuous, 20 discrete")
    p.add_argument("--batch-size", type=_positive_int, default=DEFAULT_BATCH_SIZE)
    p.add_argument("--learning-rate", "--lr", dest="lr", type=float, default=1e-3, help="Adam step size")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--activation", choices=ACTIVATIONS, default="softmax", help="gamma output activation")
    p.add_argument("--sigma-mode", choices=("fixed", "learned"), default="fixed")
    p.add_argument("--sigma", type=float, default=None, help="likelihood std (m/s^2); initial value if learned")
    p.add_argument("--latent-size", type=_positive_int, default=2)
    p.add_argument("--hidden-width", type=_positive_int, default=16)
    p.add_argument("--hidden-layers", type=_positive_int, default=3)
    p.add_argument("--kl-schedule", choices=("linear", "sigmoid", "constant"), default="linear")
    p.add_argument("--kl-warmup", type=float, default=DEFAULT_KL_WARMUP, help="fraction of steps to anneal beta over")
    p.add_argument("--beta-max", type=float, default=DEFAULT_BETA_MAX, help="final KL weight")
    p.add_argument("--max-bad-steps", type=_positive_int, default=20, help="abort after this many non-finite steps")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint (same data and settings; --epochs may grow)")
    p.add_argument("--eval-data", type=Path, default=None, help="held-out corridor .npz to evaluate on afterwards")
    add_overwrite_flag(p)
    p.set_defaults(func=_train_mlp)

    p = cli.command("eval", "mlp")
    p.add_argument("--run", "--model", dest="model", type=Path, required=True,
                   help="run folder or checkpoint stem (model.eqx/model.json)")
    p.add_argument("--data", type=Path, required=True, help="held-out corridor .npz")
    p.add_argument("--out", type=Path, default=None, help="output folder (default: the model's folder)")
    p.add_argument("--bins", type=_positive_int, default=6, help="bins of relative x-distance")
    p.add_argument("--samples-per-scene", type=_positive_int, default=8)
    p.add_argument("--seed", type=int, default=0)
    add_overwrite_flag(p)
    p.set_defaults(func=_eval_mlp)

    d = DemoConfig()
    p = cli.command(None, "demo")
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="run folder (default runs/demo)")
    p.add_argument("--n-train", type=_positive_int, default=d.n_train)
    p.add_argument("--n-test", type=_positive_int, default=d.n_test)
    p.add_argument("--epochs", type=_positive_int, default=d.epochs)
    p.add_argument("--seed", type=int, default=d.seed)
    add_overwrite_flag(p)
    p.set_defaults(func=_demo)
