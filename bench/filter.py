"""Benchmark of the responsibility filter: scenes/s, latency and compile time against qpax and OSQP in one run.

    python bench/filter.py [--quick] [--sizes 6 --batches 1024 --dtypes float32 --update]

For N = 2, 6, 12 agents, batch 1, 32, 1024, float32 and float64, "forward" and "forward_backward" (gradient of a
scalar loss of the safe controls w.r.t. gamma, u_des and states), it times ``batched_filter`` (structured solver)
and, on the same QPs in the same run, (a) ``jax.vmap(qpax.solve_qp_primal)`` on the dense problem with default
settings (differentiated the same way for "forward_backward") and (b) OSQP one scene at a time (one solver set up
once, then ``update`` + ``solve`` per scene; OSQP has no gradient, so its forward rate is the peer of both modes).
Writes ``bench/results/filter.json`` (a list of records) and ``bench/results/filter.md`` (a table), atomically.
``--quick`` runs only N = 6 at batch 32 and 1024.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import qpax
from scipy import sparse
from tqdm import tqdm

jax.config.update("jax_enable_x64", True)

from resp_env.filter import FilterInputs, FilterParams, batched_filter, build_qp, dense_inequalities  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
SEED = 0
MIN_TIME_S = 0.5
ROUNDS = 3
PEER_ROUNDS = 2  # the slower peers get fewer rounds so the full grid finishes in minutes


def scenes(seed: int, batch: int, n_agents: int, dtype):
    """Agents converging on the centre of a box sized so that several pair constraints bind."""
    rng = np.random.default_rng(seed)
    spread = 1.5 * np.sqrt(n_agents)
    pos = rng.uniform(-spread, spread, (batch, n_agents, 2))
    vel = -0.5 * pos + rng.normal(0.0, 0.5, (batch, n_agents, 2))
    return (
        jnp.asarray(rng.normal(0.0, 1.5, (batch, n_agents, 2)), dtype),
        jnp.asarray(np.concatenate([pos, vel], -1), dtype),
        jnp.asarray(rng.uniform(0.05, 2.0, (batch, n_agents)), dtype),
        jnp.ones((batch, n_agents), bool),
        jnp.full((batch, n_agents), 0.3, dtype),
    )


def rate(fn, args, rounds: int = ROUNDS) -> float:
    """Best seconds per call over ``rounds`` rounds of at least MIN_TIME_S each (other processes share the CPUs)."""
    best = np.inf
    for _ in range(rounds):
        calls, start = 0, time.perf_counter()
        while True:
            jax.block_until_ready(fn(*args))
            calls += 1
            elapsed = time.perf_counter() - start
            if elapsed >= MIN_TIME_S:
                break
        best = min(best, elapsed / calls)
    return best


def compile_time(fn, args) -> float:
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - start


def make_ours(params, mode):
    def forward(u_des, states, gamma, present, radii):
        return batched_filter(u_des, states, gamma, present, radii, params).u

    if mode == "forward":
        return jax.jit(forward)
    loss = lambda u, s, g, p, r: jnp.sum(forward(u, s, g, p, r) ** 2)  # noqa: E731
    return jax.jit(jax.grad(loss, argnums=(0, 1, 2)))


def make_qpax(params, mode):
    def dense_one(u_des, states, gamma, present, radii):
        qp, _ = build_qp(FilterInputs(u_des, states, gamma, present, radii), params)
        a, c = dense_inequalities(qp)
        n = qp.hess_diag.shape[0]
        x = qpax.solve_qp_primal(
            jnp.diag(qp.hess_diag), qp.linear, jnp.zeros((0, n), a.dtype), jnp.zeros((0,), a.dtype), a, c
        )
        return x

    forward = jax.vmap(dense_one)
    if mode == "forward":
        return jax.jit(forward)
    loss = lambda u, s, g, p, r: jnp.sum(forward(u, s, g, p, r) ** 2)  # noqa: E731
    return jax.jit(jax.grad(loss, argnums=(0, 1, 2)))


def _with_pattern(a: np.ndarray, mask: np.ndarray) -> sparse.csc_matrix:
    """``a`` as CSC with every entry of ``mask`` stored (explicit zeros too), so later updates keep the pattern."""
    rows, cols = np.nonzero(mask)
    return sparse.csc_matrix((a[rows, cols] + 0.0, (rows, cols)), shape=a.shape)


def osqp_rate(qps_np) -> float:
    """Scenes per second of one reused OSQP solver, ``update`` + ``solve`` per scene."""
    hess, lin, a_all, c_all = qps_np
    solver = osqp.OSQP()
    solver.setup(
        P=sparse.csc_matrix(np.diag(hess[0])), q=lin[0], A=_with_pattern(a_all[0], np.any(a_all != 0, axis=0)),
        l=np.full(c_all.shape[1], -np.inf), u=c_all[0], verbose=False, eps_abs=1e-5, eps_rel=1e-5,
    )
    # The sparsity pattern of A is fixed (pair rows, boxes, slack); only the values change between scenes.
    pattern = sparse.csc_matrix(np.any(a_all != 0, axis=0))
    rows, cols = pattern.nonzero()
    order = np.lexsort((rows, cols))
    rows, cols = rows[order], cols[order]
    n_scenes = hess.shape[0]
    start = time.perf_counter()
    done = 0
    while done < max(n_scenes, 50):
        k = done % n_scenes
        solver.update(
            q=lin[k], u=c_all[k], Px=hess[k], Ax=a_all[k][rows, cols],
        )
        solver.solve()
        done += 1
    return done / (time.perf_counter() - start)


def run(sizes, batches, dtypes) -> list[dict]:
    combos = [(n, b, d, m) for n in sizes for b in batches for d in dtypes for m in ("forward", "forward_backward")]
    records = []
    osqp_cache: dict = {}
    for n_agents, batch, dtype_name, mode in tqdm(combos, desc="filter bench", file=sys.stderr):
        dtype = jnp.dtype(dtype_name)
        params = FilterParams()
        args = scenes(SEED, batch, n_agents, dtype)
        ours = make_ours(params, mode)
        compile_s = compile_time(ours, args)
        peer = make_qpax(params, mode)
        compile_time(peer, args)
        ours_s, peer_s = rate(ours, args), rate(peer, args, rounds=PEER_ROUNDS)
        res = jax.jit(lambda *a: batched_filter(*a, params))(*args)
        qps, _ = jax.vmap(lambda u, s, g, p, r: build_qp(FilterInputs(u, s, g, p, r), params))(*args)
        if (n_agents, dtype_name) not in osqp_cache:
            a_all, c_all = jax.vmap(dense_inequalities)(qps)
            qps_np = tuple(np.asarray(v, np.float64) for v in (qps.hess_diag, qps.linear, a_all, c_all))
            osqp_cache[(n_agents, dtype_name)] = osqp_rate(qps_np)
        osqp_per_s = osqp_cache[(n_agents, dtype_name)]
        residual = float(jnp.max(res.diagnostics.kkt_residual))
        assert np.isfinite(residual), "non-finite KKT residual"
        scenes_per_s = batch / ours_s
        qpax_per_s = batch / peer_s
        records.append(
            dict(
                n_agents=n_agents, batch=batch, dtype=dtype_name, mode=mode,
                scenes_per_s=scenes_per_s, latency_s=ours_s, compile_s=compile_s,
                qpax_scenes_per_s=qpax_per_s, osqp_scenes_per_s=osqp_per_s,
                ratio_vs_qpax=scenes_per_s / qpax_per_s, ratio_vs_osqp=scenes_per_s / osqp_per_s,
                max_kkt_residual=residual,
                # Share of scenes the structured solver re-solved (first pass missed its tolerance) and that got
                # the safe fallback (resp_env.filter): the hot path's speed holds only while these stay rare.
                resolved_fraction=float(jnp.mean(res.diagnostics.resolved)),
                fallback_fraction=float(jnp.mean(res.diagnostics.fallback)),
            )
        )
    return records


def _share(record: dict, key: str) -> str:
    return f"{record[key]:.1%}" if key in record else "-"  # rows measured before the fallback existed


def markdown(records: list[dict], command: str, note: str = "") -> str:
    lines = [
        f"Measured by `{command}` on {platform.machine()} with {os.cpu_count()} CPU cores (shared with other "
        "processes: absolute rates are noisy, ratios within a row are from the same run)." + note,
        "",
        "| N | batch | dtype | mode | scenes/s | latency (ms) | compile (s) | qpax scenes/s | OSQP scenes/s "
        "| x qpax | x OSQP | max KKT residual | re-solved | fallback |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in records:
        lines.append(
            f"| {r['n_agents']} | {r['batch']} | {r['dtype']} | {r['mode']} | {r['scenes_per_s']:,.0f} "
            f"| {1e3 * r['latency_s']:.2f} | {r['compile_s']:.1f} | {r['qpax_scenes_per_s']:,.0f} "
            f"| {r['osqp_scenes_per_s']:,.0f} | {r['ratio_vs_qpax']:.1f} | {r['ratio_vs_osqp']:.1f} "
            f"| {r['max_kkt_residual']:.1e} | {_share(r, 'resolved_fraction')} | {_share(r, 'fallback_fraction')} |"
        )
    return "\n".join(lines) + "\n"


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def merge(old: list[dict], new: list[dict]) -> list[dict]:
    """``old`` with every row that ``new`` re-measured replaced (same n_agents, batch, dtype, mode), in order."""
    key = lambda r: (r["n_agents"], r["batch"], r["dtype"], r["mode"])  # noqa: E731
    fresh = {key(r): r for r in new}
    merged = [fresh.pop(key(r), r) for r in old]
    return merged + list(fresh.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="only N = 6 at batch 32 and 1024")
    parser.add_argument("--sizes", type=int, nargs="+", help="agent counts (default 2 6 12)")
    parser.add_argument("--batches", type=int, nargs="+", help="batch sizes (default 1 32 1024)")
    parser.add_argument("--dtypes", nargs="+", choices=("float32", "float64"), default=["float32", "float64"])
    parser.add_argument(
        "--update", action="store_true", help="re-measure only these rows and replace them in the existing results"
    )
    args = parser.parse_args()
    sizes = args.sizes or ([6] if args.quick else [2, 6, 12])
    batches = args.batches or ([32, 1024] if args.quick else [1, 32, 1024])
    command = "python " + " ".join(["bench/filter.py"] + sys.argv[1:])
    records = run(sizes, batches, args.dtypes)
    RESULTS.mkdir(parents=True, exist_ok=True)
    json_path = RESULTS / "filter.json"
    if args.update and json_path.exists():
        note = f" Rows {sizes} x {batches} x {args.dtypes} re-measured later by `{command}`."
        records = merge(json.loads(json_path.read_text()), records)
        command = "python bench/filter.py"
    else:
        note = ""
    write_atomic(json_path, json.dumps(records, indent=2) + "\n")
    table = markdown(records, command, note)
    write_atomic(RESULTS / "filter.md", table)
    print(table)


if __name__ == "__main__":
    main()
