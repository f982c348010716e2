"""Who passes first at a two-agent crossing, by CBF kind and objective, measured in the same run (issue 34's
protocol, ``scenarios.crossing_encounters``): the share of worlds where the higher gamma passes first and where
the earlier arrival does, the share of encounters whose order swapping the two gammas flips (overall and per
arrival-gap bin), collisions and the longest stop. Three draws of 256 encounters each (every one run as drawn and
swapped): gamma ratios 10-100 at arrival gaps under 1 s, equal gammas, and a ratio of 10 at gaps of 1.5-3 s.
Writes ``bench/results/crossing_order.json`` (a list of records) atomically; ``--scenario merge``: the same draws
as merges (``merge_encounters``: a main-road and a ramp agent reaching the merge point) into
``bench/results/crossing_order_merge.json``.

    python bench/crossing_order.py
    python bench/crossing_order.py --kinds conflict_point --objectives paper along_track constraint_only
    python bench/crossing_order.py --scenario merge --kinds conflict_point distance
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
from resp_env.filter import CONSTRAINT_ONLY_BETA1
from resp_env.names import OBJECTIVES
from scenarios.crossing_encounters import (EncounterConfig, crossing_encounters, encounter_params, merge_encounters,
                                          passing_order)

KINDS = ("conflict_point", "distance", "braking", "collision_cone_horizon")
DRAWS = {"ratio_10_100": EncounterConfig(seed=0), "equal": EncounterConfig(ratio_range=(1.0, 1.0), seed=1),
         "ratio_10_far": EncounterConfig(ratio_range=(10.0, 10.0), min_gap_s=1.5, max_gap_s=3.0, seed=2)}
RESULTS = Path(__file__).resolve().parent / "results"
SCENARIOS = {"intersection": (crossing_encounters, RESULTS / "crossing_order.json"),
             "merge": (merge_encounters, RESULTS / "crossing_order_merge.json")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--objectives", nargs="+", default=["paper"], choices=OBJECTIVES)
    parser.add_argument("--encounters", type=int, default=256)
    parser.add_argument("--scenario", default="intersection", choices=sorted(SCENARIOS))
    parser.add_argument("--out", type=Path, default=None, help="results file (default: by scenario, module docstring)")
    args = parser.parse_args(argv)
    draw_encounters, default_out = SCENARIOS[args.scenario]
    out = args.out or default_out
    records = []
    for objective in args.objectives:
        overrides = {"objective": objective}
        if objective == "constraint_only":
            overrides["beta1"] = CONSTRAINT_ONLY_BETA1
        for kind in args.kinds:
            params = encounter_params(kind, merge=args.scenario == "merge", **overrides)
            for draw, config in DRAWS.items():
                start = time.perf_counter()
                encounters = draw_encounters(EncounterConfig(**{**config.__dict__, "n": args.encounters}))
                summary = passing_order(params, encounters)
                records.append({"scenario": args.scenario, "kind": kind, "objective": objective, "draw": draw, **summary,
                                "wall_s": round(time.perf_counter() - start, 1), "loadavg": os.getloadavg()[0],
                                "machine": platform.machine(), "cpus": os.cpu_count(), "jax": jax.__version__})
                print(json.dumps(records[-1]))
                atomic_write_bytes(out, json.dumps(records, indent=2).encode())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
