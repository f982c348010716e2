"""Train PPO in pure JAX (``rejax.PPO`` on the gymnax face, one jitted training loop) on a resp id and compare it,
on the same seeded episodes, with a random policy, every constant action of a grid, and the scripted priority rule.

    python examples/ppo_jax.py --env-id resp/PriorityIntersection-v0 --out runs/ppo_jax_priority

Needs the optional extra ``rl`` (``pip install -e '.[rl]'``: rejax, gymnax < 1). The environment is
``wrappers.gymnax.make(env_id)``: the Gymnasium id's single-agent view (its population, its episode) as a gymnax
``Environment``. ``rejax.PPO.train`` runs collection, updates and its periodic evaluation inside one
``jax.jit`` program; the first call compiles it (reported as ``compile_s``, not in ``env_steps_per_s``).

Evaluation (``wrappers.ego_eval.ego_returns``, one compiled program per policy kind): the same ``--episodes``
episodes (episode keys of the seeds ``--eval-seed + i``: ``gymnasium.make(id).reset(seed=...)`` plays the same
ones) for the trained policy (the Gaussian head's mean), a uniformly random policy, each constant of a grid of
``--constants`` values over [-1, 1], and the scripted rule (``agents.priority_rule``; on an id without
priorities every priority is 1 and the rule is a constant). ``best_constant`` has the highest mean return on these
episodes (which favours it); ``paired_diff`` is trained minus best constant per episode (mean, 95% t-interval).

Writes ``OUT/results.json`` with the keys of ``examples/ppo_sb3.py`` (``env_id``, ``trained``, ``random``,
``best_constant`` (+ ``action``), ``paired_diff``, ``env_steps_per_s``, ``wall_s``) plus ``scripted``
(``{"mean", "sem"}``), ``scripted_minus_best_constant``, ``share_of_scripted_advantage`` and ``compile_s``;
``OUT/details.json`` (every constant, the configuration, the learning curve) and ``OUT/learning_curve.png``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _report import save_learning_curve, summary  # noqa: E402


def main(argv=None) -> int:
    from wrappers.registration import ENV_IDS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", required=True, choices=sorted(ENV_IDS))
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--total-steps", type=int, default=262_144)
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--num-steps", type=int, default=64, help="steps per environment between updates")
    parser.add_argument("--evaluations", type=int, default=8, help="points of the learning curve")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--eval-seed", type=int, default=10_000)
    parser.add_argument("--constants", type=int, default=9)
    args = parser.parse_args(argv)
    if args.episodes < 2 or args.constants < 2 or args.num_envs < 1 or args.total_steps < args.num_envs * args.num_steps:
        parser.error("--episodes and --constants must be >= 2, --total-steps >= --num-envs x --num-steps")

    started = time.perf_counter()
    import jax
    import jax.numpy as jnp
    from rejax import PPO

    from agents.priority_rule import PriorityRuleAct
    from resp_env.atomic import atomic_write_bytes
    from wrappers.ego_eval import ConstantAct, ego_returns, paired_interval, seeded_keys
    from wrappers.gymnax import make

    env, env_params = make(args.env_id)
    algo = PPO.create(env=env, env_params=env_params, num_envs=args.num_envs, num_steps=args.num_steps,
                      num_epochs=4, num_minibatches=8, total_timesteps=args.total_steps,
                      eval_freq=max(args.total_steps // args.evaluations, args.num_envs * args.num_steps),
                      learning_rate=3e-4, gamma=0.99, gae_lambda=0.95, ent_coef=0.0, clip_eps=0.2,
                      normalize_observations=True, skip_initial_evaluation=False)
    key = jax.random.PRNGKey(args.seed)
    print(f"resp: compiling PPO's training loop on {args.env_id} (one program)...", file=sys.stderr, flush=True)
    compile_start = time.perf_counter()
    train = jax.jit(algo.train).lower(key).compile()
    compile_s = time.perf_counter() - compile_start
    train_start = time.perf_counter()
    ts, (curve_lengths, curve_returns) = train(key)
    jax.block_until_ready(curve_returns)
    train_s = time.perf_counter() - train_start
    curve_returns = np.asarray(curve_returns).mean(axis=-1)
    curve_steps = np.arange(len(curve_returns)) * algo.eval_freq

    def trained_act(obs, rng):
        if algo.normalize_observations:
            obs = algo.normalize_obs(ts.obs_rms_state, obs)
        mean = algo.actor.apply(ts.actor_ts.params, obs[None], method=lambda m, o: m._action_dist(o).mean())
        return jnp.clip(mean[0], -1.0, 1.0)

    def random_act(obs, rng):
        return jax.random.uniform(rng, (1,), minval=-1.0, maxval=1.0)

    keys = seeded_keys(np.arange(args.eval_seed, args.eval_seed + args.episodes))
    n_steps = int(env_params.max_steps_in_episode)

    def returns_of(act):
        return np.asarray(ego_returns(env.core, act, keys, n_steps)["return"])

    trained = returns_of(trained_act)
    random = returns_of(random_act)
    grid = np.linspace(-1.0, 1.0, args.constants)
    constants = {float(a): returns_of(ConstantAct(jnp.asarray([a], jnp.float32))) for a in grid}
    scripted = returns_of(PriorityRuleAct(env.core.params))
    best = max(constants, key=lambda a: constants[a].mean())
    scripted_gain = paired_interval(scripted - constants[best])
    trained_gain = paired_interval(trained - constants[best])
    results = {
        "env_id": args.env_id,
        "trained": summary(trained),
        "random": summary(random),
        "best_constant": dict(summary(constants[best]), action=best),
        "scripted": summary(scripted),
        "paired_diff": trained_gain,
        "scripted_minus_best_constant": scripted_gain,
        "share_of_scripted_advantage": (trained_gain["mean"] / scripted_gain["mean"]
                                        if scripted_gain["mean"] > 0 else None),
        "env_steps_per_s": float(args.total_steps / train_s),
        "compile_s": compile_s,
        "wall_s": float(time.perf_counter() - started),
    }
    details = {"constants": {f"{a:g}": summary(r) for a, r in constants.items()},
               "per_episode": {"trained": trained.tolist(), "best_constant": constants[best].tolist(),
                               "scripted": scripted.tolist()},
               "learning_curve": {"env_steps": curve_steps.tolist(), "mean_return": curve_returns.tolist(),
                                  "episodes_per_point": int(np.asarray(curve_lengths).shape[-1])},
               "config": vars(args) | {"out": str(args.out)}, "train_s": train_s,
               "machine": {"devices": [str(d) for d in jax.devices()]}}
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out / "results.json", (json.dumps(results, indent=1) + "\n").encode())
    atomic_write_bytes(args.out / "details.json", (json.dumps(details, indent=1) + "\n").encode())
    save_learning_curve(args.out / "learning_curve.png",
                        lambda ax: ax.plot(curve_steps, curve_returns, "o-", color="C0",
                                           label="PPO (rejax's evaluation, 128 episodes)"),
                        results, f"rejax PPO on {args.env_id}")
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
