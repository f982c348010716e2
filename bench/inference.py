"""Inference latency of the transformer responsibility CVAE: 32 z samples through model + filter for one scene.

Jit-warm timings (median and p90 over repeats) of ``TransformerCVAE.sample`` for one scene, and scenes/s
when ``--batch`` scenes are vmapped. The paper reports 0.463 s for 32 samples; the target here is <= 20 ms on 2
CPU cores. Writes ``bench/results/inference.json`` with keys ``samples, latency_s, latency_p90_s, scenes_per_s,
batch, device`` (plus the configuration). Scenes come from ``--data CACHE`` (test split) or, without it, from
``training.transformer.train.synthetic_scene_samples``.

    python bench/inference.py [--run RUN | --quick] [--data CACHE] [--solver structured] [--repeats 30]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from agents.transformer_cvae import TransformerCVAE, TransformerCVAEConfig
from training.run_folder import write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default=None, help="trained run folder (default: a fresh model)")
    ap.add_argument("--quick", action="store_true", help="fresh model with the quick config (default: paper config)")
    ap.add_argument("--data", default=None, help="scene cache for real scenes")
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--solver", default="structured", choices=("structured", "qpax"))
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "inference.json"))
    args = ap.parse_args()

    if args.run:
        from training.transformer.train import load_transformer

        config = load_transformer(args.run).config
    else:
        config = TransformerCVAEConfig.quick() if args.quick else TransformerCVAEConfig()
    config = dataclasses.replace(config, filter_solver=args.solver, filter_iterations=12 if args.solver == "structured" else 20)
    model = TransformerCVAE(config, jax.random.PRNGKey(0))
    if args.run:
        trained = load_transformer(args.run)
        model = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(model), jax.tree_util.tree_leaves(trained))
    if args.data:
        from training.data.loading import load_split

        scenes, _ = load_split(args.data, "test", config.desired, args.batch, 0)
    else:
        from training.transformer.train import synthetic_scene_samples

        scenes = synthetic_scene_samples(0, args.batch, n_agents=6, history=config.history_steps, horizon=1)
    scenes = jax.tree_util.tree_map(jnp.asarray, scenes)
    one = jax.tree_util.tree_map(lambda x: x[0], scenes)

    single = jax.jit(lambda s, k: model.sample(k, s, args.samples))
    batched = jax.jit(jax.vmap(lambda s, k: model.sample(k, s, args.samples)))
    keys = jax.random.split(jax.random.PRNGKey(1), args.batch)
    jax.block_until_ready(single(one, keys[0]))
    jax.block_until_ready(batched(scenes, keys))
    lat = []
    for i in range(args.repeats):
        t = time.perf_counter()
        jax.block_until_ready(single(one, jax.random.PRNGKey(i)))
        lat.append(time.perf_counter() - t)
    bat = []
    for i in range(max(3, args.repeats // 5)):
        t = time.perf_counter()
        jax.block_until_ready(batched(scenes, jax.random.split(jax.random.PRNGKey(i), args.batch)))
        bat.append(time.perf_counter() - t)
    result = {
        "samples": args.samples,
        "latency_s": float(np.median(lat)),
        "latency_p90_s": float(np.percentile(lat, 90)),
        "scenes_per_s": float(args.batch / np.median(bat)),
        "batch": args.batch,
        "device": f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind} x{len(jax.devices())}",
        "paper_latency_s": 0.463,
        "speedup_vs_paper": float(0.463 / np.median(lat)),
        "config": config.to_dict(),
        "n_agents": int(one.present.shape[0]),
        "scenes": "cache test split" if args.data else "synthetic",
    }
    write_json(args.out, result)
    print({k: result[k] for k in ("samples", "latency_s", "latency_p90_s", "scenes_per_s", "batch", "device")})


if __name__ == "__main__":
    main()
