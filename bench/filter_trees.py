"""A/B timing of the filter from two source trees in one process, rounds interleaved (so load drift on a shared
machine hits both alike).

    python bench/filter_trees.py BASELINE_TREE [--n-agents 6 --batch 1024 --dtype float32 --rounds 6]

Imports ``resp_env`` from ``BASELINE_TREE`` (e.g. a checkout of main), jit-compiles ``batched_filter``'s forward
and forward_backward (gradient of ``sum(u^2)`` w.r.t. u_des, gamma and states, as ``bench/filter.py``) on the
bench's scenes (``bench/filter.py``'s ``scenes``), then does the same with the ``resp_env`` of this tree, and
times them alternately: each round times every (tree, mode) once (``MIN_TIME_S`` of calls each; the order is
reversed every other round). Compiled
executables keep their own modules, so the two trees never mix. Writes ``bench/results/filter_trees.json``
(atomically) and prints, by wall and by CPU time, the best scenes/s per tree and the ratio this tree / baseline
(of the best, and the median of the per-round ratios).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

HERE = Path(__file__).resolve().parent
THIS_TREE = HERE.parent
MIN_TIME_S = 0.5


def _load_filter(tree: Path):
    """``batched_filter`` of the ``resp_env`` in ``tree`` (every ``resp_env`` module dropped from the import
    cache first, so nothing of the other tree is reused)."""
    for name in [m for m in sys.modules if m == "resp_env" or m.startswith("resp_env.")]:
        del sys.modules[name]
    sys.path.insert(0, str(tree))
    try:
        module = importlib.import_module("resp_env.filter")
        importlib.import_module("resp_env.structured_qp")  # imported lazily at trace time: bind it now
    finally:
        sys.path.remove(str(tree))
    return module.batched_filter, module.FilterParams()


def _compiled(batched_filter, params, args):
    def forward(u_des, states, gamma, present, radii):
        return batched_filter(u_des, states, gamma, present, radii, params).u

    loss = lambda u, s, g, p, r: jnp.sum(forward(u, s, g, p, r) ** 2)  # noqa: E731
    fns = {"forward": jax.jit(forward), "forward_backward": jax.jit(jax.grad(loss, argnums=(0, 1, 2)))}
    for fn in fns.values():
        jax.block_until_ready(fn(*args))  # trace and compile now, while this tree's modules are imported
    return fns


def _seconds_per_call(fn, args) -> tuple[float, float]:
    """``(wall, cpu)`` seconds per call. CPU time (``time.process_time``, all threads of this process) is what
    other processes on a shared machine disturb least; wall time is what a user waits."""
    calls, start, cpu_start = 0, time.perf_counter(), time.process_time()
    while True:
        jax.block_until_ready(fn(*args))
        calls += 1
        elapsed = time.perf_counter() - start
        if elapsed >= MIN_TIME_S:
            return elapsed / calls, (time.process_time() - cpu_start) / calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("baseline", type=Path, help="source tree of the baseline (holds resp_env/)")
    parser.add_argument("--n-agents", type=int, default=6)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    parser.add_argument("--rounds", type=int, default=6)
    args = parser.parse_args()
    if not (args.baseline / "resp_env" / "filter.py").is_file():
        print(f"resp: error: {args.baseline}: not a source tree with resp_env/filter.py", file=sys.stderr)
        sys.exit(2)
    sys.path.insert(0, str(HERE))
    from filter import scenes  # bench/filter.py (imports resp_env only inside its own functions' globals)

    trees = {"baseline": args.baseline.resolve(), "this": THIS_TREE}
    data = scenes(0, args.batch, args.n_agents, jnp.dtype(args.dtype))
    compiled = {name: _compiled(*_load_filter(tree), data) for name, tree in trees.items()}
    times = {(t, m): [] for t in trees for m in ("forward", "forward_backward")}
    load = []
    for k in range(args.rounds):
        load.append(os.getloadavg()[0])
        order = list(times) if k % 2 == 0 else list(times)[::-1]  # alternate who goes first
        for tree, mode in order:
            times[(tree, mode)].append(_seconds_per_call(compiled[tree][mode], data))
    records = []
    for mode in ("forward", "forward_backward"):
        for clock, column in (("wall", 0), ("cpu", 1)):
            rate = {t: args.batch / np.array(times[(t, mode)])[:, column] for t in trees}
            records.append(dict(
                n_agents=args.n_agents, batch=args.batch, dtype=args.dtype, mode=mode, clock=clock,
                baseline_tree=str(trees["baseline"]), this_tree=str(trees["this"]), rounds=args.rounds,
                baseline_best=float(rate["baseline"].max()), this_best=float(rate["this"].max()),
                baseline_median=float(np.median(rate["baseline"])), this_median=float(np.median(rate["this"])),
                ratio_best=float(rate["this"].max() / rate["baseline"].max()),
                ratio_median_of_rounds=float(np.median(rate["this"] / rate["baseline"])),
                baseline_per_round=rate["baseline"].tolist(), this_per_round=rate["this"].tolist(),
                load_average_1min=load,
            ))
    out = HERE / "results" / "filter_trees.json"
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(records, indent=2) + "\n")
    os.replace(tmp, out)
    print("| mode | clock | baseline best scenes/s | this best | ratio (best) | ratio (median of rounds) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in records:
        print(f"| {r['mode']} | {r['clock']} | {r['baseline_best']:,.0f} | {r['this_best']:,.0f} "
              f"| {r['ratio_best']:.3f} | {r['ratio_median_of_rounds']:.3f} |")
    print(f"load average (1 min) per round: {', '.join(f'{v:.1f}' for v in load)}")


if __name__ == "__main__":
    main()
