"""Throughput of the simulated intersection by CBF kind, measured in the same run: agents through per simulated
minute, colliding episodes, deadlocked agents (entered at least 25 s before the end, neither left nor collided),
fallback steps and max slack (``scenarios.closed_loop.intersection_closed_loop``: ``intersection_v0``'s scenario
and defaults, Poisson arrivals at ``--rate`` per arm per second, gammas per agent at the extremes 0.1 / 1e4 and
log-uniform between). Writes ``bench/results/intersection_throughput.json`` (a list of records) atomically.

    python bench/intersection_throughput.py                       # 256 episodes x 60 s, rate 0.2 and 0.5
    python bench/intersection_throughput.py --envs 64 --steps 400 --rates 0.5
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
from scenarios.closed_loop import intersection_closed_loop

KINDS = ("distance", "collision_cone", "conflict_point")
OUT = Path(__file__).resolve().parent / "results" / "intersection_throughput.json"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=256)
    parser.add_argument("--steps", type=int, default=600, help="steps of 0.1 s per episode")
    parser.add_argument("--rates", type=float, nargs="+", default=[0.2, 0.5], help="arrivals per arm per second")
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    records = []
    for rate in args.rates:
        for kind in args.kinds:
            start = time.perf_counter()
            summary = intersection_closed_loop(kind, args.envs, args.steps, max_episode_agents=None, arrival_rate=rate)
            records.append({"kind": kind, "arrival_rate_per_arm_s": rate, "envs": args.envs, "steps": args.steps,
                            **summary, "wall_s": round(time.perf_counter() - start, 1),
                            "loadavg": os.getloadavg()[0], "machine": platform.machine(), "cpus": os.cpu_count(),
                            "jax": jax.__version__})
            print(json.dumps(records[-1]))
            atomic_write_bytes(args.out, json.dumps(records, indent=2).encode())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
