"""``resp train desired``: the ego-only learned desired policy (use it as ``--desired learned:RUN``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from resp_env.names import DESIRED_POLICIES
from training.cli.outputs import add_overwrite_flag, output_dir


def desired_choice(value: str) -> str:
    """argparse type of every ``--desired``: a ``resp_env.desired`` policy or ``learned:RUN`` (run must exist)."""
    if value in DESIRED_POLICIES:
        return value
    if value.startswith("learned:"):
        run = Path(value[len("learned:"):])
        if not (run / "model.json").exists():
            raise argparse.ArgumentTypeError(f"{run / 'model.json'} not found: train it with `resp train desired`")
        return f"learned:{run.resolve()}"
    raise argparse.ArgumentTypeError(f"{value!r}: choose one of {', '.join(DESIRED_POLICIES)} or learned:RUN")


def register(cli) -> None:
    p = cli.command("train", "desired")
    p.add_argument("--data", required=True, help="scene cache (.npz from `resp data interaction`)")
    p.add_argument("--out", required=True, help="run folder to write")
    p.add_argument("--max-steps", type=int, default=None, help="optimisation steps (default: the config's 800)")
    p.add_argument("--max-scenes", type=int, default=0, help="train on a random subset of this many scenes (0: all)")
    p.add_argument("--rollout-horizon", type=int, default=None, help="free-motion rollout steps of the loss (30)")
    p.add_argument("--batch-size", type=int, default=None, help="scenes per step (default: the config's)")
    p.add_argument("--seed", type=int, default=0)
    add_overwrite_flag(p)
    p.set_defaults(func=_train)


def _train(args: argparse.Namespace) -> int:
    from agents.desired_model import DesiredModelConfig
    from training.data.loading import load_split
    from training.train import describe
    from training.train_desired import train_desired

    output_dir(args.out, overwrite=args.overwrite)
    overrides = {"seed": args.seed}
    if args.max_steps is not None:
        overrides["max_steps"] = args.max_steps
    if args.batch_size is not None:
        overrides["batch_size"] = args.batch_size
    if args.rollout_horizon is not None:
        overrides["rollout_horizon"] = args.rollout_horizon
    config = DesiredModelConfig(**overrides)
    samples, settings = load_split(args.data, "train", None, args.max_scenes, args.seed)
    if samples.future.shape[1] < config.rollout_horizon:
        raise ValueError(f"{args.data} has {samples.future.shape[1]} future steps; --rollout-horizon needs {config.rollout_horizon}")
    result = train_desired(config, samples, args.out,
                           run_info={"data": str(Path(args.data).resolve()), "data_settings": settings})
    print(describe(result))
    return 0
