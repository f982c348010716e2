"""Does the simulated order follow the true gamma, by free-flow arrival gap (``training.synthetic.order``), on
synthetic-intersection caches (``resp data synthetic`` then ``resp data interaction``): every crossing pair of the
whole recordings (candidates, any time gap) and the labelled conflicts of the test split (the yield test's).
Writes ``bench/results/synthetic_order.json`` (one record per cache) atomically.

    python bench/synthetic_order.py --data /tmp/syn.npz [/tmp/syn_b.npz ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time
from pathlib import Path

from resp_env.atomic import atomic_write_bytes

OUT = Path(__file__).resolve().parent / "results" / "synthetic_order.json"


def main(argv=None) -> int:
    from training.oracle.conflicts import ConflictRules, find_candidates, yield_conflicts
    from training.data.cache import load_scene_set
    from training.data.synthetic_intersection import true_gamma_table
    from training.data.loading import cache_settings
    from training.synthetic.order import order_by_gap

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="+", required=True, help="synthetic scene caches (.npz)")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    records = []
    for cache in args.data:
        started = time.perf_counter()
        scene_set = load_scene_set(cache)
        truth = true_gamma_table(scene_set.table)
        if truth is None:
            raise SystemExit(f"{cache}: no true_gamma/ beside its track files: not a synthetic dataset")
        speed = float(cache_settings(scene_set.metadata)["desired_speed"])
        rules = ConflictRules()
        candidates = find_candidates(scene_set, dataclasses.replace(rules, min_time_gap=0.0), None)
        labelled = yield_conflicts(scene_set, rules, "test").conflicts
        record = {"cache": str(cache), "desired_speed": speed,
                  "all_crossing_pairs": order_by_gap(scene_set.table, truth, candidates, speed),
                  "labelled_test_conflicts": order_by_gap(scene_set.table, truth, labelled, speed),
                  "seconds": round(time.perf_counter() - started, 1), "machine": platform.node()}
        records.append(record)
        print(json.dumps(record, indent=1))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out, (json.dumps(records, indent=1) + "\n").encode())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
