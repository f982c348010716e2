"""How the reward scores responsibility, and whether a state-dependent responsibility pays.

1. The corridor (``bench/results/reward_incentive.json``): agent 0's episode return in the 2-agent corridor as
   a function of its gamma while its partner keeps gamma 0.5, under the per-agent reward and the shared one.
2. The priority task (``bench/results/priority_incentive.json``, issue 36): on ``priority_intersection_v0`` the
   scripted priority rule (``agents.priority_rule``) against each of ``--constants`` constant actions on the
   same ``--episodes`` seeded episodes, in two views: ``team`` (every agent acts with the policy: the PettingZoo
   env; the team's return over the episode) and ``ego`` (the Gymnasium id ``resp/PriorityIntersection-v0``: the
   ego acts, the others follow the rule; ``wrappers.ego_eval``). Per constant: the paired difference rule minus
   constant, its mean and 95% t-interval; ``rule_beats_every_constant``: every interval lies above 0.

    python bench/reward_incentive.py [--episodes 256] [--skip-corridor]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from agents.priority_rule import PriorityRuleAct, PriorityRulePolicy
from resp_env.atomic import atomic_write_bytes
from resp_env.spaces import gamma_of_action
from resp_env.vector import VectorEnv, compiled_vector
from scenarios import make_scenario
from wrappers.ego import EgoCore
from wrappers.ego_eval import ConstantAct, ConstantGammaPolicy, ego_returns, paired_interval, seeded_keys, team_returns
from wrappers.envs import priority_intersection_v0

RESULTS = Path(__file__).parent / "results" / "reward_incentive.json"
PRIORITY_RESULTS = Path(__file__).parent / "results" / "priority_incentive.json"
GAMMAS = (0.0, 0.25, 0.5, 0.75, 1.0)
PARTNER = 0.5


def mean_returns(shared: bool, n_episodes: int, seed: int) -> dict[float, tuple[float, float]]:
    """``{gamma_0: (mean return of agent 0, mean return of agent 1)}`` over ``n_episodes`` first episodes."""
    scenario = make_scenario("corridor", n_agents=2)
    params = scenario.default_params()
    params = dataclasses.replace(params, rewards=dataclasses.replace(params.rewards, shared=shared))
    venv = VectorEnv(scenario=scenario, params=params, n_envs=n_episodes, action_scale="gamma")
    v_reset, v_step = compiled_vector(venv)
    out = {}
    for g in GAMMAS:
        vstate, _ = v_reset(jax.random.PRNGKey(seed))
        actions = jnp.tile(jnp.asarray([g, PARTNER], jnp.float32), (n_episodes, 1))
        total = np.zeros((n_episodes, 2))
        finished = np.zeros(n_episodes, bool)
        for _ in range(params.horizon):
            vstate, _, rewards, _, _, info = v_step(vstate, actions)
            total += np.where(finished[:, None], 0.0, np.asarray(rewards))
            finished |= np.asarray(info.done)
            if finished.all():
                break
        out[g] = (float(total[:, 0].mean()), float(total[:, 1].mean()))
    return out


def priority_study(n_episodes: int, n_constants: int, seed: int) -> dict:
    """The rule against every constant in both views (module docstring)."""
    scenario, params = priority_intersection_v0.configure()
    n_steps = params.horizon
    keys = seeded_keys(np.arange(seed, seed + n_episodes))
    grid = np.linspace(-1.0, 1.0, n_constants)
    views = {}
    started = time.perf_counter()
    rule_team = team_returns(params, scenario, PriorityRulePolicy(), keys, n_steps)
    team = {f"{a:g}": team_returns(params, scenario, ConstantGammaPolicy(gamma_of_action(jnp.float32(a), params)),
                                   keys, n_steps) for a in grid}
    views["team"] = (rule_team, team)
    core = EgoCore(scenario=scenario, params=params, population=PriorityRulePolicy())
    rule_ego = np.asarray(ego_returns(core, PriorityRuleAct(params), keys, n_steps)["return"])
    ego = {f"{a:g}": np.asarray(ego_returns(core, ConstantAct(jnp.asarray([a], jnp.float32)), keys, n_steps)["return"])
           for a in grid}
    views["ego"] = (rule_ego, ego)
    out = {"env": "priority_intersection_v0", "episodes": n_episodes, "seeds": [seed, seed + n_episodes - 1],
           "n_steps": n_steps, "wall_s": time.perf_counter() - started, "views": {}}
    for view, (rule, constants) in views.items():
        diffs = {a: paired_interval(rule - r) for a, r in constants.items()}
        best = max(constants, key=lambda a: constants[a].mean())
        out["views"][view] = {
            "rule": {"mean": float(rule.mean()), "sem": float(rule.std(ddof=1) / np.sqrt(len(rule)))},
            "constants": {a: {"mean": float(r.mean()), "sem": float(r.std(ddof=1) / np.sqrt(len(r)))}
                          for a, r in constants.items()},
            "rule_minus_constant": diffs,
            "best_constant": best,
            "rule_beats_every_constant": bool(all(d["ci_low"] > 0 for d in diffs.values())),
        }
        beaten = sum(d["ci_low"] > 0 for d in diffs.values())
        print(f"{view:4s}: rule {rule.mean():8.3f}; best constant a={best} {constants[best].mean():8.3f}; "
              f"rule - best {diffs[best]['mean']:+.3f} [{diffs[best]['ci_low']:+.3f}, {diffs[best]['ci_high']:+.3f}]; "
              f"beats {beaten} of {len(diffs)} constants")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--constants", type=int, default=9)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--priority-out", type=Path, default=PRIORITY_RESULTS)
    parser.add_argument("--skip-corridor", action="store_true")
    args = parser.parse_args()
    if not args.skip_corridor:
        records = []
        for shared in (False, True):
            for g, (own, partner) in mean_returns(shared, args.episodes, args.seed).items():
                records.append({"reward": "shared" if shared else "per_agent", "gamma_agent0": g,
                                "gamma_partner": PARTNER, "return_agent0": own, "return_partner": partner,
                                "episodes": args.episodes, "seed": args.seed})
                print(f"{records[-1]['reward']:9s} gamma_0={g:4.2f}: agent 0 {own:8.2f}  partner {partner:8.2f}")
        atomic_write_bytes(args.out, json.dumps(records, indent=2).encode())
        print(f"wrote {args.out}")
    study = priority_study(args.episodes, args.constants, args.seed)
    study["machine"] = {"cpus": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__}
    atomic_write_bytes(args.priority_out, (json.dumps(study, indent=1) + "\n").encode())
    print(f"wrote {args.priority_out}")


if __name__ == "__main__":
    main()
