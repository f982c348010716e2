"""``resp simulate`` (closed-loop policies on a scenario), ``resp counterfactual`` (changed responsibility),
``resp eval counterfactual`` (changed responsibility over a test split's conflicts) and ``resp data scene`` (one
cache scene as a scene file for ``resp counterfactual``)."""

from __future__ import annotations

import argparse

from training.cli.outputs import add_overwrite_flag, output_dir, output_file

MODES = ("selfish", "yielding", "posterior")  # training.counterfactual.modes.MODES (not imported: no JAX here)
DEFAULT_STEPS = 60  # training.counterfactual.replay.DEFAULT_STEPS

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
    cf.add_argument("--agent", action="append", default=[],
                    help="agent to change with --mode (recorded track id, or agent id for scene files; `resp data "
                         "stats` and `resp data scene` list them); repeat for several")
    cf.add_argument("--gamma", default=None,
                    help="xF / F (F > 1): the changed agent's weight F times above the largest / below the smallest "
                         "other agent's, every step (default x10 for selfish, /10 for yielding); or an absolute gamma")
    cf.add_argument("--mode", choices=MODES, default="selfish",
                    help="selfish: above every other agent's gamma; yielding: below every other's (never against "
                         "its desired control); posterior: gamma from q(z | s, u) given the recorded controls")
    cf.add_argument("--swap", nargs=2, metavar=("A", "B"), default=None,
                    help="agents A and B exchange their gammas for the whole replay")
    cf.add_argument("--policy", "--run", dest="policy", default="fixed:1.0",
                    help="responsibility run folder, checkpoint or fixed:VALUE giving the factual gamma (default fixed:1.0)")
    cf.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                    help=f"replay steps (default {DEFAULT_STEPS} = {DEFAULT_STEPS / 10:g} s)")
    cf.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    cf.add_argument("--slots", type=int, default=6, help="agents per ego scene of a transformer policy (default 6)")
    cf.add_argument("--time", action="store_true", help="run the compiled replay a second time and report its time")
    cf.add_argument("--out", required=True, help="output folder (summary.json, comparison.png, counterfactual.gif)")
    add_overwrite_flag(cf)
    cf.set_defaults(func=_counterfactual)

    ev = cli.command("eval", "counterfactual")
    ev.add_argument("--run", "--policy", dest="run", required=True,
                    help="responsibility run folder or checkpoint (or fixed:VALUE) giving the factual gammas")
    ev.add_argument("--data", required=True, help="scene cache (.npz from `resp data interaction`)")
    ev.add_argument("--lead", type=float, default=3.0,
                    help="replays start this many seconds before the passer reaches the conflict point (default 3; "
                         "a conflict whose agents are not both observed then starts at the longest lead down to 1 s)")
    ev.add_argument("--split", choices=("test", "all"), default="test",
                    help="conflicts of the test split (default) or of the whole cache (for a model trained elsewhere)")
    ev.add_argument("--steps", type=int, default=120, help="replay steps (default 120 = 12 s)")
    ev.add_argument("--factor", default="10",
                    help="F of the selfish (xF) and yielding (/F) changes (default 10)")
    ev.add_argument("--max-conflicts", type=int, default=0, help="replay at most this many conflicts (0: all)")
    ev.add_argument("--batch", type=int, default=16, help="conflict scenes per jitted call (default 16)")
    ev.add_argument("--bootstrap", type=int, default=1000, help="bootstrap resamples of the intervals (default 1000)")
    ev.add_argument("--slots", type=int, default=6, help="agents per scene of a transformer policy (default 6)")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--out", required=True, help="output folder (counterfactual.json, counterfactual.png)")
    add_overwrite_flag(ev)
    ev.set_defaults(func=_eval_counterfactual)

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
    from training.counterfactual.replay import counterfactual_command

    summary = counterfactual_command(args.scene, args.agent, args.gamma, args.mode, args.policy, args.steps, args.seed,
                                     args.out, n_slots=args.slots, time_warm=args.time, swap=args.swap)
    print(f"objective: {summary['config']['objective']['description']}")
    for name, rule in summary["config"]["changes"].items():
        holds = summary["agents"][name].get("mode_holds")
        print(f"  {name}: {rule}" + ("" if holds is None else f" (holds at {100 * holds:.0f}% of steps)"))
    print(f"delay_s: change of arrival time at {summary['reference']}")
    for name, agent in summary["agents"].items():
        f, c = agent["factual"], agent["counterfactual"]
        mark = "*" if agent["altered"] else " "
        delay = "n/a" if agent["delay_s"] is None else f"{'>=' if agent['delay_censored'] else ''}{agent['delay_s']:+.2f} s"
        print(f"{mark} {name:>8}: gamma {f['gamma_mean']:.3g} -> {c['gamma_mean']:.3g}, min distance "
              f"{_metres(f['min_distance'])} -> {_metres(c['min_distance'])}, deviation {f['deviation']:.3f} -> "
              f"{c['deviation']:.3f}, delay {delay}")
    print("timing: " + ", ".join(f"{k} {v:.3f}" for k, v in summary["timing"].items()))
    print(f"wrote {args.out}/summary.json, comparison.png, counterfactual.gif")
    return 0


def _metres(value) -> str:
    return "n/a" if value is None else f"{value:.2f} m"


def _eval_counterfactual(args: argparse.Namespace) -> int:
    output_dir(args.out, overwrite=args.overwrite)
    from training.counterfactual.evaluate import evaluate_counterfactuals, format_report

    report = evaluate_counterfactuals(args.run, args.data, args.out, lead_s=args.lead, n_steps=args.steps,
                                      factor=args.factor, max_conflicts=args.max_conflicts, batch=args.batch,
                                      n_bootstrap=args.bootstrap, n_slots=args.slots, seed=args.seed, split=args.split)
    print(format_report(report))
    print(f"wrote {args.out}/counterfactual.json, counterfactual.png")
    return 0


def _data_scene(args: argparse.Namespace) -> int:
    output_file(args.out, overwrite=args.overwrite, suffix=".npz")
    from training.counterfactual.replay_scene import load_cache_scene, load_scene_file, save_scene_file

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
