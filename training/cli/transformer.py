"""``resp train transformer`` and ``resp eval transformer``: the sequence responsibility CVAE (Table I)."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from resp_env.names import ACTIVATIONS, CBF_KINDS, DESIRED_POLICIES, OBJECTIVES
from training.cli.outputs import add_overwrite_flag, output_dir
from training.cli.desired import desired_choice


def register(cli) -> None:
    p = cli.command("train", "transformer")
    p.add_argument("--data", required=True, help="scene cache (.npz from `resp data interaction`)")
    p.add_argument("--paper", action="store_true",
                   help="the paper's configuration (4 layers, tanh, the cache's desired policy) instead of the "
                        "recommended one (training.transformer.train.RECOMMENDED)")
    p.add_argument("--activation", default=None, choices=ACTIVATIONS,
                   help="gamma output activation (default: exp; tanh with --paper / --quick)")
    p.add_argument("--desired", default=None, type=desired_choice,
                   help=f"desired policy: {', '.join(DESIRED_POLICIES)} or learned:RUN (default: the cache's)")
    p.add_argument("--direct-u", action="store_true", help="baseline: predict u directly (no filter)")
    p.add_argument("--quick", action="store_true",
                   help="the small CPU configuration of Table I (minutes; tanh and the cache's desired by default)")
    p.add_argument("--epochs", type=int, default=None, help="override the configuration's epochs")
    p.add_argument("--max-steps", type=int, default=None,
                   help="exact number of optimisation steps of the run (stops mid-epoch if needed; 0: epochs only)")
    p.add_argument("--max-scenes", type=int, default=0, help="train on a random subset of this many scenes (0: all)")
    p.add_argument("--output-bias", type=float, default=None,
                   help="initial bias of the gamma head (e.g. 10 with --activation none and constant_acceleration)")
    p.add_argument("--learning-rate", "--lr", dest="learning_rate", type=float, default=None,
                   help="override the configuration's Adam step size")
    p.add_argument("--free-nats", type=float, default=None, help="per-agent KL floor (free bits), nats")
    p.add_argument("--history-steps", type=int, default=None,
                   help="steps of history the model conditions on (default: the configuration's; at most the "
                        "cache's history)")
    p.add_argument("--rollout-loss-weight", type=float, default=0.0,
                   help="weight (per metre) of a multi-step rollout displacement loss added to the ELBO (0: off)")
    p.add_argument("--rollout-horizon", type=int, default=10, help="steps of the training rollout (with the weight)")
    p.add_argument("--init-from", default=None,
                   help="start from this run's parameters (same architecture, activation, desired and filter)")
    p.add_argument("--cbf-kind", default=None, choices=CBF_KINDS, help="constraint family (resp_env.cbf)")
    p.add_argument("--cbf-gain", type=float, default=None,
                   help="a1 = a2 of the distance HOCBF, alpha of the cone kinds")
    p.add_argument("--cbf-margin", type=float, default=None,
                   help="CBF radius margin (m) added to every pair's summed radii (default: the configuration's; "
                        "a synthetic dataset states the simulation's in synthetic.json)")
    p.add_argument("--objective", choices=OBJECTIVES, default=None,
                   help="the filter's objective (default: along_track on --cbf-kind conflict_point, else the "
                        "configuration's, the paper's): constraint_only lets gamma act only through binding rows; "
                        "along_track lets it scale only the part of u_des along the velocity, so agents keep their "
                        "lanes (FilterParams.with_objective)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="run folder to write")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint (same data and settings; --epochs may grow)")
    add_overwrite_flag(p)
    p.set_defaults(func=_train)

    p = cli.command("eval", "transformer")
    p.add_argument("--run", "--model", dest="run", required=True, help="a run folder, or a folder of run folders")
    p.add_argument("--data", required=True, help="scene cache (.npz)")
    p.add_argument("--table", action="store_true",
                   help="write results.csv and results.md (Table I); with neither --table nor --yield: both")
    p.add_argument("--samples", type=int, default=8, help="z samples K per scene")
    p.add_argument("--max-scenes", type=int, default=0, help="evaluate a random subset of test scenes (0: all)")
    p.add_argument("--no-baselines", action="store_true", help="skip the u_des and kinematic baselines")
    p.add_argument("--plot", action="store_true", help="also draw the gamma-density figure for one test scene")
    p.add_argument("--split", choices=("test", "all"), default="test",
                   help="scenes and conflicts of the test split (default) or of the whole cache (for a model trained "
                        "on another recording); --table and --yield both use it")
    p.add_argument("--yield", dest="yield_test", action="store_true",
                   help="the yield test: does gamma rank the agent that gave way as more responsible (yield.json)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder")
    add_overwrite_flag(p)
    p.set_defaults(func=_eval)


def _train(args: argparse.Namespace) -> int:
    from training.data.cache import read_metadata
    from training.data.loading import cache_desired, load_split
    from training.transformer.evaluate import rollout_config
    from training.train import describe
    from training.run_folder import file_sha256
    from training.transformer.train import RECOMMENDED, RolloutLoss, train_transformer

    output_dir(args.out, overwrite=args.overwrite, resume=args.resume)
    metadata = read_metadata(args.data)
    recommended = not (args.paper or args.quick)
    recommended_desired = RECOMMENDED["model"]["desired"] if recommended else None
    desired = args.desired or recommended_desired or metadata.get("config", {}).get("desired_policy", "linear_feedback")
    config, training = transformer_configs(args, desired, recommended)
    if args.rollout_loss_weight < 0 or args.rollout_horizon < 1:
        raise ValueError("--rollout-loss-weight must be >= 0 and --rollout-horizon >= 1")
    samples, settings = load_split(args.data, "train", desired, args.max_scenes, args.seed)
    # The model stores its desired policy whole (gain, and a free_flow policy's road), so it acts as trained.
    policy = cache_desired(args.data, desired)
    config = dataclasses.replace(config, desired_gain=policy.gain, desired_profile=policy.profile)
    if policy.profile is not None:  # the road knowledge the run's desired policy used, for the record
        policy.profile.save(Path(args.out) / "free_flow.json")
    rollout_loss = None
    if args.rollout_loss_weight > 0:
        rollout_loss = RolloutLoss(args.rollout_loss_weight, args.rollout_horizon, rollout_config(settings, policy))
    result = train_transformer(
        config, training, samples, args.out,
        run_info={"data": str(Path(args.data).resolve()), "data_sha256": file_sha256(args.data),
                  "data_settings": settings, "quick": args.quick},
        rollout_loss=rollout_loss, init_from=args.init_from, resume=args.resume,
    )
    print(describe(result))
    return 0


def transformer_configs(args: argparse.Namespace, desired: str, recommended: bool):
    """``(TransformerCVAEConfig, TransformerTrainConfig)`` of ``train transformer``'s flags: the paper, quick or
    recommended base, then the flags. ``--cbf-kind`` replaces the filter's CBF kind and ``--cbf-gain`` sets the
    gain of the kind then active (``resp_env.cbf_kinds.with_gain``), ``--cbf-margin`` its radius margin,
    ``--objective`` the filter's objective (default ``CONFLICT_POINT_OBJECTIVE`` on the conflict-point kind)."""
    from agents.transformer_cvae import TransformerCVAEConfig
    from resp_env.cbf_kinds import with_gain
    from training.transformer.train import CONFLICT_POINT_OBJECTIVE, RECOMMENDED, TransformerTrainConfig

    base = RECOMMENDED if recommended else {"model": {}, "cbf": {}, "train": {}}
    model_settings = {"activation": "tanh", **base["model"], "desired": desired, "direct_u": args.direct_u}
    if args.activation is not None:
        model_settings["activation"] = args.activation
    if args.history_steps is not None:
        if args.history_steps < 1:
            raise ValueError(f"--history-steps must be >= 1, got {args.history_steps}")
        model_settings["history_steps"] = args.history_steps
    train_settings = {**base["train"], "seed": args.seed}
    for flag, field in (("epochs", "epochs"), ("max_steps", "max_steps"), ("output_bias", "output_bias"),
                        ("learning_rate", "learning_rate"), ("free_nats", "kl_free_nats")):
        if getattr(args, flag) is not None:
            train_settings[field] = getattr(args, flag)
    config = (TransformerCVAEConfig if args.paper else TransformerCVAEConfig.quick)(**model_settings)
    cbf = dataclasses.replace(config.filter.cbf, **base["cbf"])
    if args.cbf_kind is not None:
        cbf = dataclasses.replace(cbf, kind=args.cbf_kind)
    if args.cbf_gain is not None:
        cbf = with_gain(cbf, args.cbf_gain)
    if args.cbf_margin is not None:
        if args.cbf_margin < 0:
            raise ValueError(f"--cbf-margin must be >= 0 m, got {args.cbf_margin:g}")
        cbf = dataclasses.replace(cbf, margin=args.cbf_margin)
    filter_params = dataclasses.replace(config.filter, cbf=cbf)
    objective = args.objective
    if objective is None and cbf.kind == "conflict_point":
        objective = CONFLICT_POINT_OBJECTIVE
    if objective is not None:
        filter_params = filter_params.with_objective(objective)
    config = dataclasses.replace(config, filter=filter_params)
    training = (TransformerTrainConfig if args.paper else TransformerTrainConfig.quick)(**train_settings)
    return config, training


def _eval(args: argparse.Namespace) -> int:
    from training.transformer.evaluate import evaluate, find_runs, markdown_table

    if not args.table and not args.yield_test and not args.plot:  # none asked for: the table and the yield test
        args.table = args.yield_test = True
    output_dir(args.out, overwrite=args.overwrite)
    runs = find_runs(args.run)
    if args.table:
        rows = evaluate(runs, args.data, args.out, args.samples, args.max_scenes, args.seed, not args.no_baselines,
                        split=args.split)
        print(markdown_table(rows))
    if args.yield_test:
        from training.oracle.yield_eval import evaluate_yield

        print(json.dumps(evaluate_yield(runs, args.data, args.out, args.samples, args.max_scenes, args.seed,
                                        split=args.split), indent=1))
    if args.plot:
        from training.transformer.plots import plot_first_run

        print(json.dumps({"figure": str(plot_first_run(runs[0], args.data, args.out, args.seed))}))
    return 0
