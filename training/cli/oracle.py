"""``resp eval oracle`` (per-scene gamma fitted to the recorded controls: the bound of any encoder) and
``resp data conflicts`` (labelled conflicts printed as tables, for a look by eye)."""

from __future__ import annotations

import argparse
import json

from training.cli.outputs import add_overwrite_flag, output_dir



def _rules(args: argparse.Namespace):
    import dataclasses

    from training.oracle.conflicts import ConflictRules

    changes = {name: getattr(args, name) for name in ("max_pet_s", "max_yielder_distance", "queue_distance")
               if getattr(args, name, None) is not None}
    return dataclasses.replace(ConflictRules(), **changes)


def _add_rule_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--split", default="test", choices=("test", "train", "all"),
                   help="split whose conflicts are labelled (default: test)")
    p.add_argument("--max-pet-s", dest="max_pet_s", type=float, default=None,
                   help="label rule: largest post-encroachment time (s; default 8)")
    p.add_argument("--max-yielder-distance", dest="max_yielder_distance", type=float, default=None,
                   help="label rule: the yielder is this close to the point when the passer passes (m; default 30)")
    p.add_argument("--queue-distance", dest="queue_distance", type=float, default=None,
                   help="label rule: a vehicle this close ahead in the yielder's lane makes it a queue (m; default 12)")


def register(cli) -> None:
    p = cli.command("data", "conflicts")
    p.add_argument("cache", help="scene cache (.npz from `resp data interaction`)")
    p.add_argument("-n", "--n", dest="n", type=int, default=5, help="how many conflicts to print")
    p.add_argument("--seed", type=int, default=0, help="which random conflicts")
    p.add_argument("--removed", action="store_true", help="print candidates the label rules removed instead")
    _add_rule_flags(p)
    p.set_defaults(func=_conflicts)
    register_oracle(cli)


def _conflicts(args: argparse.Namespace) -> int:
    from training.oracle.conflicts import conflict_report
    from training.data.cache import load_scene_set

    split = None if args.split == "all" else args.split
    print(conflict_report(load_scene_set(args.cache), args.n, args.seed, _rules(args), split, args.removed))
    return 0


def register_oracle(cli) -> None:
    from training.cli.desired import desired_choice
    from resp_env.names import OBJECTIVES

    p = cli.command("eval", "oracle")
    p.add_argument("--data", required=True, help="scene cache (.npz from `resp data interaction`)")
    p.add_argument("--desired", default=None, type=desired_choice,
                   help="desired policy: a resp_env.desired name or learned:RUN (default: the cache's)")
    p.add_argument("--cbf", default="collision_cone_horizon@1",
                   help="KIND@GAIN: distance@4, collision_cone@1, collision_cone_horizon@1 (default), braking@1, "
                        "conflict_point@1 (its rows need the scenes' paths; without, its braking backstop); 'calibrated': "
                        "rows calibrated on the train split (training.oracle.calibrate, calibration.json)")
    p.add_argument("--cbf-margin", type=float, default=0.05, help="CBF radius margin (m)")
    p.add_argument("--horizon-s", type=float, default=3.0, help="horizon of collision_cone_horizon (s)")
    p.add_argument("--objective", default="paper", choices=OBJECTIVES,
                   help="paper (beta1 = 0.1), along_track (beta1 = 0.1 on the part of u_des along the velocity only) or "
                        "constraint_only (beta1 -> 0: gamma acts only through binding rows)")
    p.add_argument("--max-scenes", type=int, default=400, help="random scenes of the split (plus every conflict's)")
    p.add_argument("--steps", type=int, default=200, help="Adam steps of the fit")
    p.add_argument("--no-float64", action="store_true", help="do not enable float64 re-solves")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder")
    _add_rule_flags(p)
    add_overwrite_flag(p)
    p.set_defaults(func=_oracle)


def _oracle(args: argparse.Namespace) -> int:
    import dataclasses

    from resp_env.cbf_kinds import with_gain
    from training.oracle.fit import ORACLE_CBF, OracleConfig, oracle_filter, parse_cbf, run_oracle

    calibrated = args.cbf == "calibrated"
    kind, gain = parse_cbf("collision_cone_horizon@1" if calibrated else args.cbf)
    cbf = with_gain(dataclasses.replace(ORACLE_CBF, kind=kind, margin=args.cbf_margin, horizon_s=args.horizon_s), gain)
    config = OracleConfig(desired=args.desired, filter=oracle_filter(cbf, args.objective), max_scenes=args.max_scenes,
                          split=args.split, steps=args.steps, seed=args.seed, float64_resolve=not args.no_float64,
                          rules=_rules(args))
    output_dir(args.out, overwrite=args.overwrite)
    report = run_oracle(args.data, args.out, config, calibrate_on_train=calibrated)
    print(json.dumps({k: report[k] for k in ("explained_vs_desired", "explained_vs_gain_only", "binding_fraction")}
                     | {"yield_4s": report["yield"].get("4"), "window_1_4": report["yield"].get("window_1_4")}, indent=1))
    return 0
