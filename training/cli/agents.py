"""``resp simulate`` (closed-loop policies on a scenario), ``resp counterfactual`` (altered responsibility) and
``resp data scene`` (one cache scene as a scene file for ``resp counterfactual``)."""

from __future__ import annotations

import argparse

from training.cli.outputs import add_overwrite_flag, output_dir, output_file

POLICY_HELP = "a training run folder or model checkpoint stem (responsibility CVAE or direct-u transformer), " \
              "'desired' or 'fixed:VALUE'"


def register(cli) -> None:
    sim = cli.command(None, "simulate")
    sim.add_argument("--scenario", default="intersection", help="registered scenario (default intersection)")
    sim.add_argument("--policy", "--run", dest="policy", required=True, help=POLICY_HELP)
    sim.add_argument("--episodes", type=int, default=8, help="episodes (default 8)")
    sim.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    sim.add_argument("--steps", type=int, default=300, help="steps per episode (default 300 = 30 s)")
    sim.add_argument("--batch", type=int, default=8, help="episodes per jitted chunk (default 8)")
    sim.add_argument("--slots", type=int, default=6, help="agents per ego scene of a transformer policy (default 6)")
    sim.add_argument("--out", required=True, help="output folder (metrics.json, summary.png, episode.gif)")
    add_overwrite_flag(sim)
    sim.set_defaults(func=_simulate)

    cf = cli.command(None, "counterfactual")
    cf.add_argument("--scene", required=True, help="CACHE:INDEX (a `resp data interaction` cache) or a scene .npz file")
    cf.add_argument("--agent", action="append", required=True,
                    help="agent to alter (recorded track id, or agent id for scene files; `resp data stats` and "
                         "`resp data scene` list them); repeat for several")
    cf.add_argument("--gamma", type=float, default=None,
                    help="gamma of the altered agents (default: 10 for selfish, the convexity floor for yielding)")
    cf.add_argument("--mode", choices=("selfish", "yielding", "posterior"), default="selfish",
                    help="selfish: high gamma; yielding: the convexity floor; posterior: gamma from q(z | s, u)")
    cf.add_argument("--policy", "--run", dest="policy", default="fixed:1.0",
                    help="responsibility run folder, checkpoint or fixed:VALUE giving the factual gamma (default fixed:1.0)")
    cf.add_argument("--steps", type=int, default=30, help="replay steps (default 30 = 3 s)")
    cf.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    cf.add_argument("--slots", type=int, default=6, help="agents per ego scene of a transformer policy (default 6)")
    cf.add_argument("--time", action="store_true", help="run the compiled replay a second time and report its time")
    cf.add_argument("--out", required=True, help="output folder (summary.json, comparison.png, counterfactual.gif)")
    add_overwrite_flag(cf)
    cf.set_defaults(func=_counterfactual)

    sc = cli.command("data", "scene")
    sc.add_argument("scene", help="CACHE:INDEX: scene INDEX of a `resp data interaction` cache")
    sc.add_argument("--out", required=True, help="scene file to write (FILE.npz, the format `resp counterfactual` reads)")
    add_overwrite_flag(sc)
    sc.set_defaults(func=_data_scene)


def _simulate(args: argparse.Namespace) -> int:
    output_dir(args.out, overwrite=args.overwrite)
    from training.simulate import format_metrics, simulate

    result = simulate(args.scenario, args.policy, args.episodes, args.seed, args.steps, args.out, batch=args.batch,
                      n_slots=args.slots)
    print(format_metrics(result))
    print(f"wrote {args.out}/metrics.json, summary.png, episode.gif")
    return 0


def _counterfactual(args: argparse.Namespace) -> int:
    output_dir(args.out, overwrite=args.overwrite)
    from training.counterfactual import counterfactual_command

    summary = counterfactual_command(args.scene, args.agent, args.gamma, args.mode, args.policy, args.steps, args.seed,
                                     args.out, n_slots=args.slots, time_warm=args.time)
    for name, agent in summary["agents"].items():
        f, c = agent["factual"], agent["counterfactual"]
        mark = "*" if agent["altered"] else " "
        print(f"{mark} {name:>8}: min distance {f['min_distance']} -> {c['min_distance']}, deviation "
              f"{f['deviation']:.3f} -> {c['deviation']:.3f}, delay {agent['delay_s']:+.2f} s")
    print("timing: " + ", ".join(f"{k} {v:.3f}" for k, v in summary["timing"].items()))
    print(f"wrote {args.out}/summary.json, comparison.png, counterfactual.gif")
    return 0


def _data_scene(args: argparse.Namespace) -> int:
    output_file(args.out, overwrite=args.overwrite, suffix=".npz")
    from training.replay_scene import load_cache_scene, load_scene_file, save_scene_file

    head, sep, tail = args.scene.rpartition(":")
    if not (sep and tail.isdigit()):
        raise ValueError(f"{args.scene}: expected CACHE:INDEX (a cache file and a scene index)")
    replay = load_cache_scene(head, int(tail))
    path = save_scene_file(args.out, replay)
    saved = load_scene_file(path)
    pairs = [(mine, track) for mine, track in zip(saved.labels, replay.labels) if mine]
    print(f"wrote {path}: scene {args.scene}, {len(pairs)} agents")
    print("agent ids for `resp counterfactual --scene FILE --agent ID` (recorded track id in brackets): "
          + ", ".join(f"{mine} ({track})" for mine, track in pairs))
    return 0
