"""``resp data highway``: record highway-env intersection traffic into the INTERACTION layout."""

from __future__ import annotations

import argparse

from training.cli.outputs import add_overwrite_flag, output_dir
from training.data.highway_config import SUMMARY_NAME, HighwayConfig  # no numpy: --help answers at once


def _run(args: argparse.Namespace) -> int:
    from training.data.highway import record_dataset, scenario_dir

    output_dir(scenario_dir(args.out, args.scenario), overwrite=args.overwrite)
    config = HighwayConfig(duration_s=args.duration, scenario=args.scenario, drop_incidents=args.drop_incidents)
    summary = record_dataset(args.out, args.episodes, args.seed, config, progress=not args.quiet,
                             overwrite=args.overwrite)
    totals = summary["totals"]
    out_dir = scenario_dir(args.out, args.scenario)
    print(f"wrote {args.episodes} track file(s) and {SUMMARY_NAME} to {out_dir}")
    print(f"vehicles {totals['vehicles']}, rows {totals['rows']} ({totals['rows_written']} written), "
          f"crashes {totals['crashes']}, gridlocks {totals['gridlocks']}, {totals['wall_s']:.1f} s")
    return 0


def register(cli) -> None:
    parser = cli.command("data", "highway")
    parser.add_argument("--episodes", type=int, required=True, help="number of episodes (one track file each)")
    parser.add_argument("--seed", type=int, default=0, help="seed; episode i's reset seed derives from it (default 0)")
    parser.add_argument("--out", required=True, help="dataset root: files go to ROOT/recorded_trackfiles/<scenario>/")
    parser.add_argument("--duration", type=float, default=HighwayConfig.duration_s,
                        help=f"seconds recorded per episode (default {HighwayConfig.duration_s:g})")
    parser.add_argument("--drop-incidents", action="store_true",
                        help="drop the frames within 3 s of a crash or gridlock (all vehicles) from the files")
    parser.add_argument("--scenario", default=HighwayConfig.scenario,
                        help=f"scenario directory name (default {HighwayConfig.scenario})")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_overwrite_flag(parser)
    parser.set_defaults(func=_run)
