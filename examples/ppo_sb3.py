"""Train Stable-Baselines3 PPO on the JAX vector env of a resp id and compare it, on the same seeded episodes, with a
random policy and the best constant action.

    python examples/ppo_sb3.py --env-id resp/Corridor-v0 --out runs/ppo_sb3_corridor

Needs the optional extra ``sb3`` (a CPU torch first: ``pip install torch --index-url
https://download.pytorch.org/whl/cpu``, then ``pip install -e '.[sb3]'``). Training runs on
``wrappers.sb3.make_sb3_vec_env`` (``--num-envs`` environments, one compiled step for all of them) under SB3's
``VecMonitor`` and ``VecNormalize`` (observations only). Torch uses ``--torch-threads`` threads (default 1: on a
small machine JAX's step and torch's update share the cores; more threads only contend).

Evaluation: the same ``--episodes`` episodes (evaluation seeds ``--eval-seed + i``; ``gymnasium.make(id)`` reset
with that seed is episode i) for every policy, each run to the end of the ego's episode: the trained policy
(deterministic), a uniformly random policy, and each constant action of a grid of ``--constants`` values over
the action space [-1, 1]; ``best_constant`` is the constant with the highest mean return. ``paired_diff`` is
trained minus best constant per episode: its mean and a 95% t-interval (the same episodes, so the pairing removes
the variation between episodes). Note the best constant is picked on these episodes, which favours it.

Writes ``OUT/results.json`` (``env_id``, ``trained``, ``random``, ``best_constant`` (each ``{"mean", "sem"}`` of the
return; ``best_constant`` also ``action``), ``paired_diff`` (``{"mean", "ci_low", "ci_high"}``),
``env_steps_per_s`` (training env-steps over training wall time, PPO's updates included, compilation not: the
vector env's reset and step are compiled before), ``wall_s`` (the whole
run)), ``OUT/details.json`` (every constant's mean, the configuration) and ``OUT/learning_curve.png``.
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
from wrappers.ego_eval import paired_interval  # noqa: E402

def evaluate(env_id: str, seeds: list[int], act, num_envs: int, env_kwargs: dict) -> np.ndarray:
    """Return of each evaluation episode under ``act(obs (B, D)) -> actions (B, 1)``: rounds of ``num_envs``
    environments (the training's vector env, so nothing compiles again), environment b of a round reset with its
    seed and run to the end of its first episode."""
    import gymnasium

    env = gymnasium.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", **env_kwargs)
    returns = []
    for start in range(0, len(seeds), num_envs):
        chunk = seeds[start:start + num_envs]
        obs, _ = env.reset(seed=chunk + [chunk[-1]] * (num_envs - len(chunk)))  # padding environments are ignored
        total, live = np.zeros(num_envs), np.ones(num_envs, bool)
        while live.any():
            obs, rewards, terminated, truncated, _ = env.step(act(obs))
            total += np.where(live, rewards, 0.0)
            live &= ~(terminated | truncated)
        returns.extend(total[: len(chunk)])
    env.close()
    return np.asarray(returns)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env-id", required=True,
                        choices=["resp/Corridor-v0", "resp/Intersection-v0", "resp/PriorityIntersection-v0"])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--total-steps", type=int, default=100_000)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--eval-seed", type=int, default=10_000)
    parser.add_argument("--constants", type=int, default=9)
    parser.add_argument("--torch-threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.episodes < 2 or args.constants < 2 or args.num_envs < 1 or args.total_steps < 1:
        parser.error("--episodes and --constants must be >= 2, --num-envs and --total-steps >= 1")

    started = time.perf_counter()
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from resp_env.atomic import atomic_write_bytes
    from wrappers.sb3 import make_sb3_vec_env

    torch.set_num_threads(args.torch_threads)
    env_kwargs: dict = {}
    venv = VecNormalize(VecMonitor(make_sb3_vec_env(args.env_id, num_envs=args.num_envs, seed=args.seed,
                                                    **env_kwargs)), norm_reward=False)

    class Curve(BaseCallback):
        def __init__(self):
            super().__init__()
            self.points: list[tuple[int, float]] = []

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.points.append((self.num_timesteps, float(info["episode"]["r"])))
            return True

    curve = Curve()
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=1024, n_epochs=5, learning_rate=3e-4, gamma=0.99,
                seed=args.seed, device="cpu", verbose=0)
    venv.reset()  # compiles the vector env's reset and step (once; a second process loads them from the cache)
    venv.step(np.zeros((args.num_envs, 1), np.float32))
    train_start = time.perf_counter()
    model.learn(total_timesteps=args.total_steps, callback=curve)
    train_s = time.perf_counter() - train_start
    venv.training = False

    seeds = [args.eval_seed + i for i in range(args.episodes)]
    trained = evaluate(args.env_id, seeds, lambda obs: model.predict(venv.normalize_obs(obs), deterministic=True)[0],
                       args.num_envs, env_kwargs)
    rng = np.random.default_rng(args.seed)
    random = evaluate(args.env_id, seeds, lambda obs: rng.uniform(-1, 1, (len(obs), 1)).astype(np.float32),
                      args.num_envs, env_kwargs)
    grid = np.linspace(-1.0, 1.0, args.constants)
    constants = {float(a): evaluate(args.env_id, seeds, lambda obs, a=a: np.full((len(obs), 1), a, np.float32),
                                    args.num_envs, env_kwargs) for a in grid}
    best = max(constants, key=lambda a: constants[a].mean())
    results = {
        "env_id": args.env_id,
        "trained": summary(trained),
        "random": summary(random),
        "best_constant": dict(summary(constants[best]), action=best),
        "paired_diff": paired_interval(trained - constants[best]),
        "env_steps_per_s": float(model.num_timesteps / train_s),
        "wall_s": float(time.perf_counter() - started),
    }
    details = {"constants": {f"{a:g}": summary(r) for a, r in constants.items()},
               "per_episode": {"trained": trained.tolist(), "best_constant": constants[best].tolist()},
               "config": vars(args) | {"out": str(args.out)}, "train_s": train_s}
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(args.out / "results.json", (json.dumps(results, indent=1) + "\n").encode())
    atomic_write_bytes(args.out / "details.json", (json.dumps(details, indent=1) + "\n").encode())
    save_learning_curve(args.out / "learning_curve.png", lambda ax: plot_training_points(ax, curve.points), results,
                        f"SB3 PPO on {args.env_id}")
    print(json.dumps(results))
    return 0


def plot_training_points(ax, points) -> None:
    if points:
        steps, returns = np.array(points).T
        window = max(1, len(returns) // 20)
        smooth = np.convolve(returns, np.ones(window) / window, mode="valid")
        ax.plot(steps, returns, ".", ms=2, alpha=0.3, color="C0", label="training episodes")
        ax.plot(steps[window - 1:], smooth, color="C0", label=f"mean of {window}")


if __name__ == "__main__":
    sys.exit(main())
