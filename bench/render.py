"""Benchmark ``render()`` of the Gymnasium ids (``rgb_array``, 480 px frames): ms per frame against the env's own
``step`` in the same run (the peer). Writes ``bench/results/render.json`` (a list of records, one per id and
``--label``; a rerun replaces the records of its label) atomically.

Each record: ``env_id``, ``label``, ``frame_shape``, ``render_ms`` (wall clock: median, mean, p90 over ``--frames``
frames after ``--warmup`` frames), ``render_cpu_ms`` (mean CPU time of this process per frame: what a frame costs
on a machine shared with other jobs, where the wall clock also counts waiting for a core), ``step_ms`` (median of
the same steps), ``render_over_step``, ``loadavg`` (``/proc/loadavg`` at the start), ``config``. The scenes are
the ids' defaults with the filter off (drawing does not depend on it, and the run compiles in seconds); one frame
after each step of a zero action. ``before`` = the renderer that redrew the whole figure per frame (commit
b26ff17), ``after`` = the cached background.

    python bench/render.py --label after                       # both ids
    python bench/render.py --label after --png-dir /tmp/frames # also the first and last frames as PNG
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import gymnasium
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import wrappers  # noqa: E402, F401  (registers the ids)
from resp_env.atomic import atomic_write_bytes  # noqa: E402
from scenarios import make_scenario  # noqa: E402

RESULTS = Path(__file__).parent / "results" / "render.json"
SCENARIOS = {"resp/Corridor-v0": "corridor", "resp/Intersection-v0": "intersection"}


def measure(env_id: str, frames: int, warmup: int, png_dir: Path | None) -> dict:
    params = make_scenario(SCENARIOS[env_id]).default_params(use_filter=False)
    env = gymnasium.make(env_id, params=params, render_mode="rgb_array")
    env.reset(seed=0)
    render_s, render_cpu_s, step_s, shots = [], [], [], []
    action = np.zeros(env.action_space.shape, np.float32)
    for t in range(warmup + frames):
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        stepped, cpu = time.perf_counter(), time.process_time()
        frame = env.render()
        done, cpu_done = time.perf_counter(), time.process_time()
        if t >= warmup:
            step_s.append(stepped - start)
            render_s.append(done - stepped)
            render_cpu_s.append(cpu_done - cpu)
        if t in (0, warmup + frames - 1):
            shots.append(frame)
        if terminated or truncated:
            env.reset(seed=t + 1)
    if png_dir is not None:
        import imageio.v2 as imageio

        png_dir.mkdir(parents=True, exist_ok=True)
        for i, shot in enumerate(shots):
            imageio.imwrite(png_dir / f"{SCENARIOS[env_id]}_{i}.png", shot)
    env.close()
    ms = 1e3 * np.asarray(render_s)
    return {
        "env_id": env_id,
        "frame_shape": list(frame.shape),
        "render_ms": {"median": float(np.median(ms)), "mean": float(ms.mean()), "p90": float(np.percentile(ms, 90))},
        "render_cpu_ms": float(1e3 * np.mean(render_cpu_s)),
        "step_ms": float(1e3 * np.median(step_s)),
        "render_over_step": float(np.median(render_s) / np.median(step_s)),
        "frames": frames,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--label", required=True, help="name of this run's records (e.g. before / after)")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--env-ids", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    parser.add_argument("--png-dir", type=Path, default=None)
    args = parser.parse_args(argv)
    loadavg = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else None
    config = {"platform": platform.platform(), "cpu_count": os.cpu_count(), "matplotlib_backend": "agg",
              "command": "python bench/render.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    records = [dict(measure(env_id, args.frames, args.warmup, args.png_dir), label=args.label, loadavg=loadavg,
                    config=config) for env_id in args.env_ids]
    for record in records:
        print(json.dumps({k: record[k] for k in ("env_id", "label", "render_ms", "render_cpu_ms", "step_ms",
                                                 "render_over_step", "loadavg")}))
    kept = json.loads(RESULTS.read_text()) if RESULTS.exists() else []
    kept = [r for r in kept if not (r["label"] == args.label and r["env_id"] in args.env_ids)]
    atomic_write_bytes(RESULTS, (json.dumps(kept + records, indent=1) + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
