"""Benchmark the simulator: agent-steps/s of the batched core (with the filter) and of the PettingZoo wrapper,
against highway-env ``intersection-v0`` (vehicle-steps/s) and MPE2 ``simple_spread_v4`` (agent-steps/s), measured
in the same run. Writes ``bench/results/env.json`` (a list of records) atomically.

    python bench/env.py            # full
    python bench/env.py --quick    # shorter timings (smoke)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import numpy as np

from resp_env.atomic import atomic_write_bytes
from resp_env.pettingzoo_env import RespParallelEnv
from resp_env.rollout import rollout_jit
from scenarios import make_scenario

RESULTS = Path(__file__).parent / "results" / "env.json"


def time_core(n_agents: int, n_envs: int, n_steps: int, repeats: int) -> tuple[float, dict]:
    scenario = make_scenario("corridor", n_agents=n_agents)
    params = scenario.default_params(horizon=n_steps)
    _, traj = rollout_jit(jax.random.PRNGKey(0), params, scenario, None, n_envs, n_steps)  # compile
    jax.block_until_ready(traj)
    best = 0.0
    for r in range(repeats):
        start = time.perf_counter()
        _, traj = rollout_jit(jax.random.PRNGKey(r + 1), params, scenario, None, n_envs, n_steps)
        jax.block_until_ready(traj)
        elapsed = time.perf_counter() - start
        best = max(best, float(np.asarray(traj.acted).sum()) / elapsed)
    return best, {"solver": params.filter.solver, "n_steps": n_steps, "collisions": int(np.asarray(traj.collided).sum())}


def time_wrapper(n_agents: int, seconds: float) -> float:
    scenario = make_scenario("corridor", n_agents=n_agents)
    env = RespParallelEnv(scenario, scenario.default_params(horizon=100))
    env.reset(seed=0)
    env.step({})  # compile
    agent_steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        if not env.agents:
            env.reset()
        agent_steps += len(env.agents)
        env.step({a: env.action_space(a).sample() for a in env.agents})
    return agent_steps / (time.perf_counter() - start)


def time_highway(seconds: float) -> float:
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
        vehicle_steps += n_vehicles * frames_per_step
        if terminated or truncated:
            env.reset()
    return vehicle_steps / (time.perf_counter() - start)


def time_mpe(n_agents: int, seconds: float) -> float:
    from mpe2 import simple_spread_v4

    env = simple_spread_v4.parallel_env(N=n_agents, max_cycles=100, continuous_actions=False)
    env.reset(seed=0)
    agent_steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        if not env.agents:
            env.reset()
        agent_steps += len(env.agents)
        env.step({a: env.action_space(a).sample() for a in env.agents})
    return agent_steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short timings")
    parser.add_argument("--n-agents", type=int, default=6)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    seconds = 3.0 if args.quick else 10.0
    n_steps, repeats = (50, 2) if args.quick else (100, 3)

    highway = time_highway(seconds)
    mpe = time_mpe(args.n_agents, seconds)
    print(f"highway-env intersection-v0: {highway:,.0f} vehicle-steps/s; MPE2 simple_spread: {mpe:,.0f} agent-steps/s")
    config = {"quick": args.quick, "seed": 0, "jax": jax.__version__, "platform": platform.platform(),
              "backend": jax.default_backend(), "cpu_count": os.cpu_count()}
    records = []
    for what, n_envs, rate, extra in (
        [("core", n, *time_core(args.n_agents, n, n_steps, repeats)) for n in (1, 64, 1024)]
        + [("wrapper", 1, time_wrapper(args.n_agents, seconds), {})]
    ):
        record = {
            "what": what, "n_agents": args.n_agents, "n_envs": n_envs, "agent_steps_per_s": rate,
            "highway_vehicle_steps_per_s": highway, "mpe_agent_steps_per_s": mpe,
            "ratio_vs_highway": rate / highway, "ratio_vs_mpe": rate / mpe, **extra, "config": config,
        }
        print(f"{what:8s} n_envs={n_envs:5d}: {rate:12,.0f} agent-steps/s  x{rate / highway:7.1f} highway  "
              f"x{rate / mpe:6.1f} MPE")
        records.append(record)
    atomic_write_bytes(args.out, json.dumps(records, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
