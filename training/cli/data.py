"""``resp data interaction`` (recordings -> scene cache), ``resp data stats`` (distributions of a cache) and ``resp data
synthetic`` (a simulated intersection with known gamma, written as recordings)."""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

from resp_env.names import CBF_KINDS, DESIRED_POLICIES
from training.cli.outputs import add_overwrite_flag, output_dir, output_file


def register(cli) -> None:
    p = cli.command("data", "interaction")
    p.add_argument("--root", required=True, help="dataset root holding recorded_trackfiles/")
    p.add_argument("--scenario", required=True, help="scenario directory name under recorded_trackfiles/")
    p.add_argument("--files", nargs="+", default=None, help="track file names to use (default: all in the scenario)")
    p.add_argument("--desired", default="linear_feedback", choices=DESIRED_POLICIES, help="desired-control policy")
    p.add_argument("--out", required=True, help="cache file to write (.npz)")
    p.add_argument("--desired-speed", type=float, default=None, help="fixed desired speed (m/s); default: scene max")
    p.add_argument("--n-max", type=int, default=6, help="agent slots per scene (ego + nearest)")
    p.add_argument("--history", type=int, default=30, help="history steps (10 Hz)")
    p.add_argument("--horizon", type=int, default=30, help="ground-truth future steps (10 Hz)")
    p.add_argument("--accel-window", type=int, default=1, help="odd moving-average window of the control (frames)")
    p.add_argument("--radius-mode", default="half_width", choices=("half_width", "equal_area", "covering"),
                   help="disc radius from length and width (resp_env.geometry)")
    p.add_argument("--agent-types", default="vehicle_egos", choices=("vehicle_egos", "vehicles_only", "all"),
                   help="vehicle_egos (default): only vehicles are egos, pedestrians/bicycles stay as neighbours; "
                        "vehicles_only: pedestrians/bicycles dropped; all: everyone is an ego")
    p.add_argument("--test-fraction", type=float, default=0.2)
    p.add_argument("--block-frames", type=int, default=300, help="split block length (frames)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split")
    p.add_argument("--map", default=None, metavar="FILE.osm",
                   help="Lanelet2 map of the scenario (read by lanelet2; default: ROOT/maps/<scenario>.osm if it "
                        "exists). Without one the scenes carry no lane routes, as before")
    p.add_argument("--route", default="driven", choices=("driven", "causal"),
                   help="path the scene samples carry: driven (the lanelet route the track drove; analysis and "
                        "counterfactual replays) or causal (chosen from the history alone: prediction). The cache "
                        "keeps both")
    p.add_argument("--route-points", type=int, default=64, help="points W of every path (arc-length resampled)")
    add_overwrite_flag(p)
    p.set_defaults(func=run_interaction)

    s = cli.command("data", "stats")
    s.add_argument("cache", help="cache written by `resp data interaction`")
    s.add_argument("--plots", "--out", dest="plots", default=None,
                   help="directory for the PNGs, stats.json and scenes.csv (default: CACHE_stats/)")
    add_overwrite_flag(s)
    s.add_argument("--activity-split", default="test", choices=("train", "test", "none"),
                   help="split on which constraint activity per CBF kind and gain is measured ('none': skip)")
    s.add_argument("--geometry", default="half_width", help="disc geometry for the activity (resp_env.geometry)")
    s.add_argument("--pair-range", type=float, default=30.0, help="pairs counted for the activity are within this (m)")
    s.add_argument("--max-scenes", type=int, default=0, help="activity on a random subset of scenes (0: all)")
    s.add_argument("--families", default=None,
                   help="comma-separated KIND@GAIN to measure (default: distance@1,2,4, collision_cone@1,2,4, "
                        "collision_cone_horizon@1,2)")
    s.set_defaults(func=run_stats)

    g = cli.command("data", "synthetic")
    g.add_argument("--out", required=True, help="dataset root to write (recorded_trackfiles/, maps/, true_gamma/)")
    g.add_argument("--episodes", type=int, default=48, help="simulated episodes, one track file each")
    g.add_argument("--steps", type=int, default=1200, help="steps per episode (0.1 s)")
    g.add_argument("--cbf-kind", default="conflict_point", choices=CBF_KINDS, help="constraint family of the simulation")
    g.add_argument("--arrival-rate", type=float, default=0.2, help="arrivals per second per arm")
    g.add_argument("--law-basis", choices=("road", "route"), default="route",
                   help="the gamma law's priority side: the major (x-axis) road, or a straight route (turning traffic "
                        "gives way; visible in the ego frame)")
    g.add_argument("--entry-speed-fraction", type=float, default=0.5,
                   help="agents enter at this fraction of the desired speed (below 1 they accelerate after entering)")
    g.add_argument("--seed", type=int, default=0)
    add_overwrite_flag(g)
    g.set_defaults(func=run_synthetic)


def run_interaction(args: argparse.Namespace) -> int:
    import numpy as np

    from training.data.cache import save_scene_set
    from training.data.interaction import read_scenario
    from training.data.scenes import SceneConfig, build_scene_set
    from training.data.split import SplitConfig

    from training.data.maps import default_map_path, load_map
    from training.data.routes import RouteConfig, format_route_stats, with_routes

    output_file(args.out, overwrite=args.overwrite, suffix=".npz")
    config = SceneConfig(n_max=args.n_max, history=args.history, horizon=args.horizon,
                         accel_window=args.accel_window, radius_mode=args.radius_mode,
                         desired_policy=args.desired, desired_speed=args.desired_speed,
                         agent_types=args.agent_types, route_path=args.route)
    route_config = RouteConfig(n_points=args.route_points)
    map_path = args.map
    if map_path is None and default_map_path(args.root, args.scenario).is_file():
        map_path = default_map_path(args.root, args.scenario)
    road = load_map(map_path) if map_path is not None else None  # a bad map fails before the tracks are read
    split = SplitConfig(test_fraction=args.test_fraction, block_frames=args.block_frames, seed=args.seed)
    t0 = time.perf_counter()
    table, summary = read_scenario(args.root, args.scenario, args.files, progress=True)
    t_read = time.perf_counter()
    scene_set = build_scene_set(table, summary, config, split, progress=True)
    t_index = time.perf_counter()
    if road is not None:
        scene_set = with_routes(scene_set, road, route_config, progress=True)
    t_routes = time.perf_counter()
    samples = scene_set.samples(progress=True)  # materialise once: checks every scene and times the builder
    t_build = time.perf_counter()
    bad = ~np.isfinite(samples.history).all(axis=(1, 2, 3))
    if bad.any():
        raise ValueError(f"{int(bad.sum())} scenes have non-finite features (first: scene {int(np.argmax(bad))})")
    scene_set.metadata["command"] = {"root": str(args.root), "scenario": args.scenario, "files": args.files}
    path = save_scene_set(scene_set, args.out)
    t_save = time.perf_counter()
    meta = scene_set.metadata
    n = scene_set.n_scenes
    print(f"read {meta['read']['rows_read']} rows from {len(meta['read']['files'])} file(s) in {t_read - t0:.2f} s")
    for reason, count in sorted(meta["skipped_rows"].items()):
        print(f"  skipped {count} rows: {reason} (e.g. {', '.join(meta['skipped_examples'].get(reason, [])[:3])})")
    print(f"  gaps in tracks: {meta['read']['gaps']} ({meta['read']['gap_frames']} missing frames, left unobserved)")
    print(f"rows used: {meta['rows_used']} (= read - skipped), one ego scene each; "
          f"{meta['skipped_scenes']['split_boundary']} excluded at split boundaries, "
          f"{meta['skipped_scenes']['non_vehicle_ego']} non-vehicle egos (--agent-types {args.agent_types})")
    print(f"scenes: {n} (train {meta['split']['n_train']}, test {meta['split']['n_test']}); "
          f"agents beyond n_max: {meta['scenes']['agents_beyond_n_max']} agent-scene pairs; "
          f"overlapping discs at T: {meta['scenes']['overlapping_pairs_at_T']} pairs")
    if road is None:
        print(f"map: none (no --map and no {default_map_path(args.root, args.scenario)}): scenes carry no lane routes, "
              f"everything else as without a map")
    else:
        print(f"map: {road.path} ({road.describe()}; {len(road.stop_lines)} stop lines, {len(road.regulatory_elements)} "
              f"regulatory elements); routes in {t_routes - t_index:.2f} s, scene paths: {args.route}")
        print(format_route_stats(scene_set.metadata["routes"]["stats"]))
    build_s = (t_build - t_read) - (t_routes - t_index)  # scenes without the route matching
    print(f"built in {build_s:.2f} s ({n / max(build_s, 1e-9):.0f} scenes/s; index {t_index - t_read:.2f} s), "
          f"total {t_save - t0:.2f} s; cache {path} {os.path.getsize(path) / 1e6:.2f} MB; desired policy {args.desired}")
    return 0


def _percentiles(values) -> dict:
    """Count, mean and percentiles of ``values (N,)``."""
    import numpy as np

    qs = (1, 5, 25, 50, 75, 95, 99)
    return {"n": int(values.size), "mean": float(values.mean()), **{f"p{q}": float(np.percentile(values, q)) for q in qs}}


def _scene_agents(scene_set) -> list[list[str]]:
    """Recorded track ids of every scene's agent slots (ego first), the names ``resp counterfactual`` takes."""
    return [[label for label in scene_set.agent_labels(i) if label] for i in range(scene_set.n_scenes)]


def run_stats(args: argparse.Namespace) -> int:
    import numpy as np

    from resp_env.atomic import atomic_write_bytes
    from resp_env.features import rotate
    from training.data.cache import load_scene_set
    from training.run_folder import new_figure, save_figure

    from training.progress import phase

    cache = Path(args.cache)
    plots = Path(args.plots) if args.plots else cache.with_name(cache.stem + "_stats")
    output_dir(plots, overwrite=args.overwrite, flag="--plots")
    with phase("load cache"):
        scene_set = load_scene_set(cache)
    table = scene_set.table
    # Accelerations in each agent's own frame (longitudinal along psi, lateral to its left).
    local = rotate(scene_set.control, -table.psi)
    speed = np.hypot(table.vx, table.vy)
    source_frame = table.row_source * (int(table.frame.max()) + 1) + table.frame
    _, agents_per_frame = np.unique(source_frame, return_counts=True)
    ego_split = scene_set.split
    stats = {
        "cache": str(cache),
        "desired": scene_set.metadata["desired"],
        "accel_longitudinal": _percentiles(local[:, 0]),
        "accel_lateral": _percentiles(local[:, 1]),
        "accel_norm": _percentiles(np.hypot(local[:, 0], local[:, 1])),
        "speed": _percentiles(speed),
        "agents_per_frame": _percentiles(agents_per_frame.astype(float)),
        "scenes": {"train": int((ego_split == 0).sum()), "test": int((ego_split == 1).sum())},
        "fraction_accel_norm_below_0.5": float((np.hypot(local[:, 0], local[:, 1]) < 0.5).mean()),
    }
    for name in ("accel_longitudinal", "accel_lateral", "speed", "agents_per_frame"):
        s = stats[name]
        print(f"{name:>20}: n={s['n']} mean={s['mean']:.3f} p5={s['p5']:.3f} p50={s['p50']:.3f} p95={s['p95']:.3f}")
    print(f"{'scenes':>20}: train {stats['scenes']['train']}, test {stats['scenes']['test']}; "
          f"|a| < 0.5 m/s^2 in {100 * stats['fraction_accel_norm_below_0.5']:.1f}% of rows")

    def save(fig, name):
        fig.tight_layout()
        save_figure(fig, plots / name, dpi=120)

    fig, ax = new_figure(figsize=(6, 4))
    bins = np.linspace(-4, 4, 161)
    ax.hist(np.clip(local[:, 0], -4, 4), bins=bins, alpha=0.6, label="longitudinal")
    ax.hist(np.clip(local[:, 1], -4, 4), bins=bins, alpha=0.6, label="lateral")
    ax.set(xlabel="acceleration (m/s$^2$, clipped to ±4)", ylabel="rows", title="Accelerations (agent frame)")
    ax.legend()
    save(fig, "acceleration.png")
    fig, ax = new_figure(figsize=(6, 4))
    ax.hist(speed, bins=80)
    ax.set(xlabel="speed (m/s)", ylabel="rows", title="Speeds")
    save(fig, "speed.png")
    fig, ax = new_figure(figsize=(6, 4))
    ax.hist(agents_per_frame, bins=np.arange(agents_per_frame.max() + 2) - 0.5)
    ax.set(xlabel="agents in the frame", ylabel="frames", title="Agents per frame")
    save(fig, "agents_per_frame.png")
    if scene_set.routes is None:
        print("routes: none (the cache was built without a map)")
    else:
        from training.data.routes import format_causal_stats, format_route_stats, route_stats

        stats["routes"] = route_stats(scene_set.routes, table)
        print(format_route_stats(stats["routes"]))
        print(format_causal_stats(stats["routes"]))
    if args.activity_split != "none":
        from resp_env.geometry import check_geometry
        from training.data.constraint_stats import (
            ActivityConfig,
            format_activity,
            measure,
            parse_families,
        )

        check_geometry(args.geometry)
        families = parse_families(args.families) if args.families else ActivityConfig().families
        config = ActivityConfig(families=families, geometry=args.geometry, pair_range=args.pair_range)
        activity = measure(scene_set, args.activity_split, config, args.max_scenes)
        stats["constraint_activity"] = activity
        print(format_activity(activity))
    atomic_write_bytes(plots / "stats.json", json.dumps(stats, indent=2).encode())
    agents = _scene_agents(scene_set)
    lines = ["scene,split,agent_ids"] + [f"{i},{'test' if split else 'train'},{' '.join(ids)}"
                                         for i, (split, ids) in enumerate(zip(ego_split, agents))]
    atomic_write_bytes(plots / "scenes.csv", ("\n".join(lines) + "\n").encode())
    print(f"{'agent ids':>20}: (recorded track ids, ego first; for `resp counterfactual --scene {cache}:INDEX --agent ID`)")
    for i, ids in enumerate(agents[:5]):
        print(f"{'scene ' + str(i):>20}: {' '.join(ids)}")
    print(f"wrote {plots}/acceleration.png, speed.png, agents_per_frame.png, stats.json, scenes.csv "
          f"(agent ids of all {len(agents)} scenes)")
    return 0


def run_synthetic(args: argparse.Namespace) -> int:
    from resp_env.gamma_laws import PriorityRoadLaw
    from training.data.synthetic_intersection import SyntheticIntersectionConfig, write_synthetic_intersection
    from training.progress import progress_bar

    out = output_dir(args.out, overwrite=args.overwrite)
    config = SyntheticIntersectionConfig(n_episodes=args.episodes, n_steps=args.steps, seed=args.seed,
                                         cbf_kind=args.cbf_kind, arrival_rate=args.arrival_rate,
                                         entry_speed_fraction=args.entry_speed_fraction,
                                         law=PriorityRoadLaw(basis=args.law_basis))
    bar = progress_bar(total=config.n_episodes, desc="simulating episodes", unit="episode")
    t0 = time.perf_counter()
    record = write_synthetic_intersection(out, config, progress=lambda done, _total: bar.update(done - bar.n))
    bar.close()
    summary = record["summary"]
    print(f"{summary['episodes']} episodes x {config.n_steps} steps on {config.cbf_kind} in {time.perf_counter() - t0:.1f} s: "
          f"{summary['tracks']} tracks ({summary['assertive_tracks']} assertive, {summary['major_road_tracks']} on the "
          f"major road, {summary['priority_tracks']} on the law's priority side), {summary['colliding_episodes']} "
          f"colliding episodes, {summary['fallback_steps']} fallback steps")
    print(f"wrote {out}/recorded_trackfiles/{config.scenario}/, maps/{config.scenario}.osm, true_gamma/, synthetic.json; "
          f"next: resp data interaction --root {out} --scenario {config.scenario} --desired-speed {config.desired_speed} "
          f"--out CACHE.npz, then resp train transformer --data CACHE.npz {record['train_flags']} --out RUN")
    return 0
