"""How the reward scores responsibility: agent 0's episode return in the 2-agent corridor as a function of its
gamma while its partner keeps gamma 0.5, under the per-agent reward and the cooperative (shared) one.
Writes ``bench/results/reward_incentive.json``.

    python bench/reward_incentive.py [--episodes 256]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from resp_env.atomic import atomic_write_bytes
from resp_env.vector import VectorEnv, compiled_vector
from scenarios import make_scenario

RESULTS = Path(__file__).parent / "results" / "reward_incentive.json"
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    records = []
    for shared in (False, True):
        for g, (own, partner) in mean_returns(shared, args.episodes, args.seed).items():
            records.append({"reward": "shared" if shared else "per_agent", "gamma_agent0": g, "gamma_partner": PARTNER,
                            "return_agent0": own, "return_partner": partner, "episodes": args.episodes,
                            "seed": args.seed})
            print(f"{records[-1]['reward']:9s} gamma_0={g:4.2f}: agent 0 {own:8.2f}  partner {partner:8.2f}")
    atomic_write_bytes(args.out, json.dumps(records, indent=2).encode())
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
