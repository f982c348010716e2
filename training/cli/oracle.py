"""``resp eval oracle`` (per-scene gamma fitted to the recorded controls: the bound of any encoder) and
``resp data conflicts`` (labelled conflicts printed as tables, for a look by eye)."""

from __future__ import annotations

import argparse



def _rules(args: argparse.Namespace):
    import dataclasses

    from training.conflicts import ConflictRules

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


def _conflicts(args: argparse.Namespace) -> int:
    from training.conflicts import conflict_report
    from training.data.cache import load_scene_set

    split = None if args.split == "all" else args.split
    print(conflict_report(load_scene_set(args.cache), args.n, args.seed, _rules(args), split, args.removed))
    return 0
