"""Benchmark the simulator against its peers, measured in the same run; writes ``bench/results/env.json`` (a list
of records) atomically.

Records (``what``):

- ``core``: the batched core with the filter (``rollout_jit``: one ``lax.scan``), agent-steps/s, at 6 agents for
  1, 64 and 1,024 envs and at every ``--agents`` count for ``--sweep-envs`` envs; ``compile_s`` = first call
  minus a timed call.
- ``vector``: the vectorised API (``resp_env.vector.VectorEnv``, one jitted ``step`` per call from Python, with
  auto-reset) at 6 agents x 1,024 envs, with ``ratio_vs_core`` against the core row of the same configuration;
  ``vector_numpy`` the same through ``wrappers.vector.RespVectorEnv`` (the gymnasium vector env, numpy in and
  out).
- ``first_call``: seconds from a fresh process's first ``reset`` to its first ``step`` result (one env, jitted,
  filter on, corridor) at each ``--first-call-agents`` count: ``cold_s`` with an empty persistent compilation
  cache (``resp_env.compilation_cache``), ``cached_s`` in a second process that finds the first one's cache.
- ``first_call_gym`` (``--first-call-ids``, with ``--first-call-only``): the same two fresh processes for what a
  Gymnasium user runs, ``import resp`` ... ``gymnasium.make(id)`` + ``reset(seed=0)`` + one ``step``, per id:
  ``cold_s`` / ``cached_s`` and their parts (``cold`` / ``cached``: ``import_s``, ``make_s``, ``reset_s``,
  ``step_s``).
- ``wrapper``: the PettingZoo ``ParallelEnv`` (``wrappers.envs.corridor_v0``, filter on), one env, actions
  sampled from the action spaces, with ``reset_ms`` (median ``reset(seed)``). ``--wrapper-only`` runs only these
  rows (MPE2 measured before and after each, ``ratio_vs_mpe`` to their mean), written to
  ``bench/results/env_wrapper.json``.
- ``gym_vector`` / ``gym_sync`` (``--gym-vector``, a separate mode run alone, written to
  ``bench/results/env_gymnasium.json``): env-steps/s of ``gymnasium.make_vec("resp/Corridor-v0", num_envs=1024,
  vectorization_mode="vector_entry_point")`` against ``vectorization_mode="sync"`` with 16 envs, same run,
  actions sampled from the action space, with ``ratio_vs_sync``; for the id's default configuration (2 agents)
  and for 6 agents.

Peers: MPE2 ``simple_spread_v4`` (PettingZoo parallel API, discrete actions sampled the same way) at the same
agent count, agent-steps/s; highway-env ``intersection-v0``, counted in **vehicle-steps per policy step** (each
``env.step`` advances every vehicle on the road by one policy step = ``simulation_frequency / policy_frequency``
simulation frames; ``highway_vehicle_frames_per_s`` gives the per-frame count too). JaxMARL is not installed
(reason in each record's ``jaxmarl`` field).

    python bench/env.py            # full: agents 2, 6, 12, 24, 50
    python bench/env.py --quick    # a few minutes: agents 2, 6, 12, short timings
    python bench/env.py --first-call-only --first-call-agents 6 24 64   # only the first-call rows
    python bench/env.py --first-call-only --first-call-agents --first-call-ids resp/Corridor-v0 resp/Intersection-v0
    python bench/env.py --gym-vector   # only the Gymnasium make_vec rows
    python bench/env.py --wrapper-only --agents 6   # only the wrapper rows and their MPE2 peer (about a minute)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from resp_env.atomic import atomic_write_bytes
from resp_env.rollout import rollout_jit
from resp_env.vector import VectorEnv, compiled_vector
from scenarios import make_scenario
from wrappers.envs import corridor_v0
from wrappers.vector import RespVectorEnv

RESULTS = Path(__file__).parent / "results" / "env.json"
GYM_RESULTS = Path(__file__).parent / "results" / "env_gymnasium.json"
WRAPPER_RESULTS = Path(__file__).parent / "results" / "env_wrapper.json"
JAXMARL = ("not measured: `pip install jaxmarl` (0.2.0) would keep jax 0.10.2 but replace gymnasium 1.4.0 with "
           "1.3.0 and add flax/orbax/gcsfs/tensorstore to the shared environment; its MPE needs flax, so a "
           "--no-deps install does not import either")


def corridor(n_agents: int, horizon: int):
    scenario = make_scenario("corridor", n_agents=n_agents)
    return scenario, scenario.default_params(horizon=horizon)


def time_rollout(scenario, params, n_envs: int, n_steps: int, repeats: int):
    """``(best agent-steps/s, first call s, its elapsed s, its trajectory)`` of ``rollout_jit``: one first call
    (trace, compile, run), then ``repeats`` timed calls with fresh keys."""
    start = time.perf_counter()
    _, traj = rollout_jit(jax.random.PRNGKey(0), params, scenario, None, n_envs, n_steps)
    jax.block_until_ready(traj)
    first = time.perf_counter() - start
    best, best_elapsed, best_traj = 0.0, first, traj
    for r in range(repeats):
        start = time.perf_counter()
        _, traj = rollout_jit(jax.random.PRNGKey(r + 1), params, scenario, None, n_envs, n_steps)
        jax.block_until_ready(traj)
        elapsed = time.perf_counter() - start
        rate = float(np.asarray(traj.acted).sum()) / elapsed
        if rate > best:
            best, best_elapsed, best_traj = rate, elapsed, traj
    return best, first, best_elapsed, best_traj


def time_core(n_agents: int, n_envs: int, n_steps: int, repeats: int) -> tuple[float, dict]:
    scenario, params = corridor(n_agents, n_steps)
    best, first, best_elapsed, traj = time_rollout(scenario, params, n_envs, n_steps, repeats)
    return best, {"solver": params.filter.solver, "n_steps": n_steps, "compile_s": max(first - best_elapsed, 0.0),
                  "collisions": int(np.asarray(traj.collided).sum())}


def time_vector(n_agents: int, n_envs: int, n_steps: int, repeats: int) -> tuple[float, float, dict]:
    """Agent-steps/s of ``VectorEnv`` (functional) and ``RespVectorEnv`` over ``n_steps`` steps."""
    scenario, params = corridor(n_agents, n_steps)
    venv = VectorEnv(scenario=scenario, params=params, n_envs=n_envs, action_scale="gamma")
    v_reset, v_step = compiled_vector(venv)
    start = time.perf_counter()
    vstate, _ = v_reset(jax.random.PRNGKey(0))
    jax.block_until_ready(v_step(vstate, vstate.env.gamma))
    compile_s = time.perf_counter() - start
    best = 0.0
    for r in range(repeats):
        vstate, _ = v_reset(jax.random.PRNGKey(r + 1))
        jax.block_until_ready(vstate)
        agent_steps, start = 0, time.perf_counter()
        for _ in range(n_steps):
            active = vstate.env.present
            vstate, *_ = v_step(vstate, vstate.env.gamma)
            agent_steps += active  # device arrays: summed once at the end, no per-step sync
        jax.block_until_ready(vstate)
        best = max(best, float(np.asarray(agent_steps).sum()) / (time.perf_counter() - start))
    np_env = RespVectorEnv(scenario, params, n_envs=n_envs)
    np_env.reset(seed=0)
    np_env.step(np_env.action_space.sample())
    np_best = 0.0
    for r in range(repeats):
        _, infos = np_env.reset(seed=r + 1)
        active, agent_steps, start = infos["active"], 0, time.perf_counter()
        for _ in range(n_steps):
            agent_steps += int(active.sum())
            _, _, _, _, infos = np_env.step(np_env.action_space.sample())
            active = infos["active"]
        np_best = max(np_best, agent_steps / (time.perf_counter() - start))
    return best, np_best, {"n_steps": n_steps, "compile_s": compile_s}


_FIRST_CALL = """
import time
start = time.perf_counter()
import jax
from resp_env.env import reset, step
from scenarios import make_scenario
scenario = make_scenario("corridor", n_agents={n})
params = scenario.default_params(horizon=100)
state, _ = jax.jit(reset, static_argnums=(1, 2))(jax.random.PRNGKey(0), params, scenario)
out = jax.jit(step, static_argnums=3)(jax.random.PRNGKey(1), state, state.gamma, params)
jax.block_until_ready(out)
print(time.perf_counter() - start)
"""


def _cold_then_cached(script: str) -> tuple[str, str]:
    """The last stdout line of ``script`` run in two fresh processes sharing one persistent compilation cache,
    empty for the first (cold) and holding what it left for the second (cached)."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "RESP_COMPILATION_CACHE": cache}
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        lines = []
        for _ in range(2):
            out = subprocess.run([sys.executable, "-c", script], env=env, check=True, capture_output=True, text=True,
                                 cwd=Path(__file__).resolve().parents[1])
            lines.append(out.stdout.strip().splitlines()[-1])
    return lines[0], lines[1]


def time_first_call(n_agents: int) -> dict:
    """``cold_s`` / ``cached_s``: reset + step of one env in a fresh process, empty cache / the cache it left."""
    cold, cached = _cold_then_cached(_FIRST_CALL.format(n=n_agents))
    return {"cold_s": float(cold), "cached_s": float(cached)}


_FIRST_CALL_GYM = """
import time, json
start = time.perf_counter()
import gymnasium
import wrappers  # noqa: F401  (registers the resp/ ids)
imported = time.perf_counter()
env = gymnasium.make({env_id!r})
made = time.perf_counter()
env.reset(seed=0)
was_reset = time.perf_counter()
env.step(env.action_space.sample())
stepped = time.perf_counter()
print(json.dumps({{"import_s": imported - start, "make_s": made - imported, "reset_s": was_reset - made,
                  "step_s": stepped - was_reset, "total_s": stepped - start}}))
"""


def time_first_call_gym(env_id: str) -> dict:
    """``cold_s`` / ``cached_s``: import + ``gymnasium.make(env_id)`` + reset + step in a fresh process, empty cache /
    the cache it left; ``cold`` / ``cached`` hold the parts."""
    cold, cached = (json.loads(line) for line in _cold_then_cached(_FIRST_CALL_GYM.format(env_id=env_id)))
    return {"cold_s": cold["total_s"], "cached_s": cached["total_s"], "cold": cold, "cached": cached}


def time_wrapper(n_agents: int, seconds: float) -> tuple[float, dict]:
    env = corridor_v0.parallel_env(n_agents=n_agents, max_cycles=100, fixed_roster=False)
    start = time.perf_counter()
    env.reset(seed=0)
    env.step({})
    compile_s = time.perf_counter() - start
    resets = []
    for seed in range(20):
        start = time.perf_counter()
        env.reset(seed=seed)
        resets.append(time.perf_counter() - start)
    rate = parallel_agent_steps_per_s(env, seconds)
    return rate, {"reset_ms": 1e3 * float(np.median(resets)), "compile_s": compile_s}


def parallel_agent_steps_per_s(env, seconds: float) -> float:
    """Agent-steps/s of a PettingZoo ``ParallelEnv`` (already reset) for ``seconds``: actions sampled from its
    action spaces, reset whenever every agent is done. The one loop of the resp wrapper and of the MPE peer."""
    agent_steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        if not env.agents:
            env.reset()
        agent_steps += len(env.agents)
        env.step({a: env.action_space(a).sample() for a in env.agents})
    return agent_steps / (time.perf_counter() - start)


def time_highway(seconds: float) -> tuple[float, float]:
    """``(vehicle-steps per policy step / s, vehicle simulation frames / s)`` of highway-env intersection-v0."""
    import gymnasium
    import highway_env  # noqa: F401  (registers the envs)

    env = gymnasium.make("intersection-v0")
    env.reset(seed=0)
    cfg = env.unwrapped.config
    frames_per_step = cfg["simulation_frequency"] // cfg["policy_frequency"]
    vehicle_steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        n_vehicles = len(env.unwrapped.road.vehicles)
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        vehicle_steps += n_vehicles
        if terminated or truncated:
            env.reset()
    rate = vehicle_steps / (time.perf_counter() - start)
    return rate, rate * frames_per_step


def time_mpe(n_agents: int, seconds: float) -> float:
    from mpe2 import simple_spread_v4

    env = simple_spread_v4.parallel_env(N=n_agents, max_cycles=100, continuous_actions=False)
    env.reset(seed=0)
    return parallel_agent_steps_per_s(env, seconds)


def time_gym_vector(mode: str, num_envs: int, seconds: float, config: dict) -> tuple[float, dict]:
    """Env-steps/s of ``gymnasium.make_vec("resp/Corridor-v0", num_envs, vectorization_mode=mode, **config)``."""
    import gymnasium

    import wrappers  # noqa: F401  (registers the ids)

    env = gymnasium.make_vec("resp/Corridor-v0", num_envs=num_envs, vectorization_mode=mode, **config)
    start = time.perf_counter()
    env.reset(seed=0)
    env.step(env.action_space.sample())
    compile_s = time.perf_counter() - start
    env.reset(seed=1)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(env.action_space.sample())
        steps += 1
    rate = steps * num_envs / (time.perf_counter() - start)
    env.close()
    return rate, {"vectorization_mode": mode, "vector_class": type(env).__name__, "compile_s": compile_s,
                  "steps": steps}


def gym_vector_main(args) -> None:
    """The ``--gym-vector`` mode: make_vec's JAX vector env (1,024 envs) against sync (16 envs), same run."""
    seconds = 3.0 if args.quick else 10.0
    out = args.out if args.out != RESULTS else GYM_RESULTS
    common = {"id": "resp/Corridor-v0", "seed": 0, "jax": jax.__version__, "platform": platform.platform(),
              "backend": jax.default_backend(), "cpu_count": os.cpu_count(),
              "command": "python bench/env.py --gym-vector" + (" --quick" if args.quick else "")}
    records = []
    # The id's default configuration (2 agents), then 6 agents (the filter's share of a step grows with N).
    for env_config in ({}, {"n_agents": 6, "max_cycles": 100}):
        sync, sync_extra = time_gym_vector("sync", 16, seconds, env_config)
        vector, vector_extra = time_gym_vector("vector_entry_point", 1024, seconds, env_config)
        config = dict(common, env_config=env_config)
        rows = [
            {"what": "gym_sync", "num_envs": 16, "env_steps_per_s": sync, **sync_extra, "config": config},
            {"what": "gym_vector", "num_envs": 1024, "env_steps_per_s": vector, "ratio_vs_sync": vector / sync,
             **vector_extra, "config": config},
        ]
        for row in rows:
            print(f"{row['what']:10s} {env_config} num_envs={row['num_envs']:5d}: {row['env_steps_per_s']:12,.0f} "
                  "env-steps/s" + (f"  x{row['ratio_vs_sync']:.1f} sync" if "ratio_vs_sync" in row else ""), flush=True)
        records += rows
        atomic_write_bytes(out, json.dumps(records, indent=2).encode())
    print(f"wrote {out}")


def wrapper_row(n_agents: int, seconds: float, config: dict) -> dict:
    """The ``wrapper`` record at ``n_agents``: MPE2 right before and right after the wrapper (the machine's load
    drifts; the wrapper, Python-bound like MPE2, is the row whose ratio it moves most), the ratio to their mean."""
    mpe_before = time_mpe(n_agents, seconds)
    rate, extra = time_wrapper(n_agents, seconds)
    mpe_after = time_mpe(n_agents, seconds)
    mpe = 0.5 * (mpe_before + mpe_after)
    return {"what": "wrapper", "n_agents": n_agents, "n_envs": 1, "agent_steps_per_s": rate,
            "mpe_agent_steps_per_s": mpe, "mpe_before_after": [mpe_before, mpe_after], "ratio_vs_mpe": rate / mpe,
            "step_ms": 1e3 * n_agents / rate, **extra, "config": config}


def wrapper_main(args) -> None:
    """The ``--wrapper-only`` mode: the PettingZoo wrapper rows against MPE2 (``wrapper_row``), nothing else."""
    seconds = 3.0 if args.quick else 8.0
    out = args.out if args.out != RESULTS else WRAPPER_RESULTS
    agents = [int(a) for a in (args.agents or "6").split(",")]
    config = {"quick": args.quick, "jax": jax.__version__, "platform": platform.platform(),
              "backend": jax.default_backend(), "cpu_count": os.cpu_count(), "load_1min": os.getloadavg()[0],
              "xla_flags": os.environ.get("XLA_FLAGS", ""), "command": "python " + " ".join(sys.argv)}
    records = []
    for n in agents:
        row = wrapper_row(n, seconds, config)
        print(f"wrapper N={n}: {row['agent_steps_per_s']:,.0f} agent-steps/s ({row['step_ms']:.3f} ms/step, reset "
              f"{row['reset_ms']:.2f} ms), MPE2 {row['mpe_agent_steps_per_s']:,.0f}: x{row['ratio_vs_mpe']:.2f}",
              flush=True)
        records.append(row)
        atomic_write_bytes(out, json.dumps(records, indent=2).encode())
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short timings, agents 2, 6, 12 (a few minutes)")
    parser.add_argument("--agents", type=str, default=None, help="comma-separated agent counts of the sweep")
    parser.add_argument("--sweep-envs", type=int, default=None, help="envs per sweep row (full 1024, quick 64)")
    parser.add_argument("--gym-vector", action="store_true",
                        help="only the Gymnasium make_vec rows (vector_entry_point x1024 vs sync x16)")
    parser.add_argument("--first-call-agents", type=int, nargs="*", default=[6, 24, 64],
                        help="agent counts of the first_call rows")
    parser.add_argument("--first-call-only", action="store_true", help="only the first_call rows (no peers)")
    parser.add_argument("--first-call-ids", nargs="*", default=[],
                        help="Gymnasium ids of first_call_gym rows (make + reset + step in a fresh process)")
    parser.add_argument("--wrapper-only", action="store_true",
                        help="only the wrapper rows and MPE2 at the same agent counts (written to env_wrapper.json)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.gym_vector:
        gym_vector_main(args)
        return
    if args.wrapper_only:
        wrapper_main(args)
        return
    if args.first_call_only:
        config = {"jax": jax.__version__, "platform": platform.platform(), "cpu_count": os.cpu_count(),
                  "load_1min": os.getloadavg()[0], "command": "python " + " ".join(sys.argv)}
        rows = {"first_call"} if args.first_call_agents else set()
        rows |= {"first_call_gym"} if args.first_call_ids else set()
        records = [r for r in (json.loads(args.out.read_text()) if args.out.exists() else [])
                   if r.get("what") not in rows]
        for env_id in args.first_call_ids:
            row = {"what": "first_call_gym", "env_id": env_id, **time_first_call_gym(env_id), "config": config}
            print(f"first_call_gym {env_id}: cold {row['cold_s']:.1f} s, cached {row['cached_s']:.1f} s "
                  f"(cached parts: {row['cached']})", flush=True)
            records.append(row)
            atomic_write_bytes(args.out, json.dumps(records, indent=2).encode())
        for n in args.first_call_agents:
            row = {"what": "first_call", "n_agents": n, "n_envs": 1, **time_first_call(n), "config": config}
            print(f"first_call N={n}: cold {row['cold_s']:.1f} s, cached {row['cached_s']:.1f} s", flush=True)
            records.append(row)
            atomic_write_bytes(args.out, json.dumps(records, indent=2).encode())
        return
    seconds = 2.0 if args.quick else 8.0
    n_steps, repeats = (30, 1) if args.quick else (100, 2)
    agents = [int(a) for a in (args.agents or ("2,6,12" if args.quick else "2,6,12,24,50")).split(",")]
    sweep_envs = args.sweep_envs or (64 if args.quick else 1024)
    vector_envs = 256 if args.quick else 1024

    highway, highway_frames = time_highway(seconds)
    mpe = {n: time_mpe(n, seconds) for n in sorted(set(agents) | {6})}
    print(f"highway-env intersection-v0: {highway:,.0f} vehicle-steps/s (per policy step), "
          f"{highway_frames:,.0f} vehicle-frames/s")
    print("MPE2 simple_spread agent-steps/s: " + ", ".join(f"N={n}: {r:,.0f}" for n, r in mpe.items()))
    config = {"quick": args.quick, "seed": 0, "jax": jax.__version__, "platform": platform.platform(),
              "backend": jax.default_backend(), "cpu_count": os.cpu_count(), "agents": agents,
              "sweep_envs": sweep_envs, "command": "python bench/env.py" + (" --quick" if args.quick else "")}
    records = []

    def record(what, n_agents, n_envs, rate, **extra):
        row = {
            "what": what, "n_agents": n_agents, "n_envs": n_envs, "agent_steps_per_s": rate,
            "highway_vehicle_steps_per_s": highway, "highway_vehicle_frames_per_s": highway_frames,
            "highway_count": "vehicle-steps per policy step", "mpe_agent_steps_per_s": mpe.get(n_agents),
            "ratio_vs_highway": rate / highway,
            "ratio_vs_mpe": rate / mpe[n_agents] if n_agents in mpe else None, "jaxmarl": JAXMARL,
            **extra, "config": config,
        }
        ratio = f"x{row['ratio_vs_mpe']:6.1f} MPE" if row["ratio_vs_mpe"] is not None else ""
        print(f"{what:12s} N={n_agents:3d} n_envs={n_envs:5d}: {rate:12,.0f} agent-steps/s  "
              f"x{rate / highway:7.1f} highway  {ratio}  " + " ".join(f"{k}={v:.3g}" for k, v in extra.items()
                                                                      if isinstance(v, float)), flush=True)
        records.append(row)
        atomic_write_bytes(args.out, json.dumps(records, indent=2).encode())  # a long sweep keeps what it has
        return row

    core_rows = {}
    for n_envs in (1, 64, vector_envs):
        rate, extra = time_core(6, n_envs, n_steps, repeats)
        core_rows[(6, n_envs)] = record("core", 6, n_envs, rate, **extra)["agent_steps_per_s"]
    rate, np_rate, extra = time_vector(6, vector_envs, n_steps, repeats)
    core = core_rows[(6, vector_envs)]
    record("vector", 6, vector_envs, rate, ratio_vs_core=rate / core, **extra)
    record("vector_numpy", 6, vector_envs, np_rate, ratio_vs_core=np_rate / core, **extra)
    for n in sorted({6} | {a for a in agents if a <= 12}):
        # The peer again right before the wrapper: the machine's load drifts over a long run, and the wrapper
        # (Python-bound like MPE2) is the row whose ratio it moves most.
        mpe_adjacent = time_mpe(n, seconds)
        rate, extra = time_wrapper(n, seconds)
        record("wrapper", n, 1, rate, mpe_adjacent_agent_steps_per_s=mpe_adjacent,
               ratio_vs_mpe_adjacent=rate / mpe_adjacent, **extra)
    sweep_steps = max(n_steps // 5, 10)  # the fixed-iteration solver costs the same every step
    for n in agents:
        if (n, sweep_envs) in core_rows:
            continue
        rate, extra = time_core(n, sweep_envs, sweep_steps, repeats)
        core_rows[(n, sweep_envs)] = record("core", n, sweep_envs, rate, **extra)["agent_steps_per_s"]
    atomic_write_bytes(args.out, json.dumps(records, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
