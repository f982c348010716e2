"""Do agents keep their lanes under each filter objective? The intersection's closed loop
(``scenarios.closed_loop.intersection_closed_loop``: mixed gammas, a third at ``LOW_GAMMA``, a third at the top of the
range) on one CBF kind, once per objective and once without the filter, in the same run: the share of agents whose
largest distance from their route exceeds 2 m and 5 m, beside collisions, deadlocks and throughput. Under the
paper's objective a low gamma scales the whole desired control down, its turning part too; ``along_track`` keeps
the part across the velocity (``resp_env.filter`` module docstring). Writes ``bench/results/lane_keeping.json``
atomically.

    python bench/lane_keeping.py
    python bench/lane_keeping.py --kind distance --envs 64 --steps 500
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax

from resp_env.atomic import atomic_write_bytes
from resp_env.names import CBF_KINDS, OBJECTIVES
from scenarios.closed_loop import intersection_closed_loop

RESULTS = Path(__file__).resolve().parent / "results" / "lane_keeping.json"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kind", default="conflict_point", choices=CBF_KINDS)
    parser.add_argument("--objectives", nargs="+", default=list(OBJECTIVES), choices=OBJECTIVES)
    parser.add_argument("--envs", type=int, default=128)
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    records = []
    for objective in [*args.objectives, None]:  # None: the same episodes without the filter
        start = time.perf_counter()
        summary = intersection_closed_loop(args.kind, args.envs, args.steps, seed=args.seed, objective=objective,
                                           use_filter=objective is not None)
        records.append({"kind": args.kind, "objective": objective or "no_filter", "envs": args.envs,
                        "steps": args.steps, "seed": args.seed, **summary,
                        "wall_s": round(time.perf_counter() - start, 1), "loadavg": os.getloadavg()[0],
                        "machine": platform.machine(), "cpus": os.cpu_count(), "jax": jax.__version__})
        print(json.dumps(records[-1]), flush=True)
        atomic_write_bytes(args.out, json.dumps(records, indent=2).encode())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
