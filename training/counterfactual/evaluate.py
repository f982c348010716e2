"""Is gamma causal in the simulator? ``resp eval counterfactual`` (``counterfactual.json``, ``counterfactual.png``).

Conflicts: the labelled crossing conflicts of the cache's test split, by the definition ``resp eval transformer
--yield`` and ``resp eval oracle`` use (``training.oracle.conflicts``; the rule counts go to ``labels``). Each is
replayed from ``--lead`` seconds before the passer reached the conflict point in the recording, in a scene that
holds both agents (at the longest lead from ``--lead`` down to 1 s, in 0.5 s steps, at which both are observed;
``training.counterfactual.replay_scene``: routes along the recorded tracks for the whole replay), under the factual gammas of
the policy and under each change of ``CHANGES``:

- ``swap``: the yielder and the passer exchange their gammas at every step (``--swap``);
- ``yielder_selfish`` / ``passer_selfish``: that agent's weight ``F`` times the largest other agent's, every
  step; ``yielder_yielding`` / ``passer_yielding``: ``1 / F`` of the smallest other's, never below the
  objective's desired floor (``training.counterfactual.modes``; ``--factor F``, default 10).

Per change (over the conflicts whose order is determined in both worlds; 95% bootstrap intervals over
conflicts, ``--bootstrap`` resamples):

- ``order_flip``: share of conflicts whose passing order (who reaches the conflict point first in the replay)
  differs from the factual replay's; also split by whether the pair's CBF row binds in the factual replay
  (``order_flip_binding`` / ``order_flip_not_binding``): where the row never binds, no gamma can change the order;
- ``collision``: share of replays with any collision (``n_new``: not in the factual replay);
- ``delay_s``: per agent (yielder, passer) the change of its arrival time at the conflict point (s, positive:
  later; ``training.counterfactual.outcomes.delay``; censored values are lower bounds, counted);
- ``min_distance``: the pair's smallest clearance, factual and counterfactual, and the changed agent's change of
  its smallest clearance to anyone (``changed_agent_change``: the yielding target is that it never drops by more
  than 0.1 m);
- ``mode_holds``: share of replays in which the changed agent's gamma was above (selfish) / below (yielding)
  every other present agent's at every step;
- ``above_speed_limit``, ``against_route``, ``off_route``: replays with an agent above the env's speed limit,
  driving backwards along its route, or more than 2.5 m from it (``training.counterfactual.outcomes``);
  ``off_route_beyond_factual``: replays whose largest distance from a route exceeds the factual one's by 1 m.

``factual``: share of conflicts whose factual replay keeps the recorded order (``order_matches_recording``) and
whose pair row binds (``pair_row_binds``), collisions, undetermined orders, and the distribution of
``desired_arrival_gap_s``. Per conflict, ``desired_arrival_s``: when the yielder and the passer would reach the
conflict point following their desired controls alone from the replay's start (``desired_arrivals``; ``gap_s``
yielder minus passer): a gap near 0 was a contest, a large one was decided by who came first. Per world,
``gamma_mean_yielder`` / ``gamma_mean_passer``: the gammas the filter used, averaged over the replay; and
``factual.weight_ratio`` (``weight_ratios``): their filter weights ``gamma + beta1``, passer over yielder (a ratio
``R`` between the weights overturns ``order_time_per_decade log10(R)`` seconds of arrival advantage: a gamma far
below ``beta1`` leaves the weight at ``beta1`` whatever the gammas' ratio).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from training.counterfactual.replay import (
    policy_desired,
    policy_gamma_range,
    replay_params,
    run_worlds,
    speed_limit,
    with_road_speeds,
)
from training.counterfactual.modes import ABOVE, BELOW, GammaChange, mode_holds, objective_of, parse_gamma
from training.counterfactual.outcomes import agent_outcomes, delay, pair_gap, pair_row_binds
from training.progress import phase, progress_bar
from training.counterfactual.replay_scene import ReplayScene, materialize_rows, replay_from_sample, route_waypoints, row_labels
from training.oracle.conflicts import pair_scene_rows, yield_conflicts
from resp_env.features import world_to_ego
from training.data.scenes import DT
from agents.policies import FixedGammaPolicy, load_policy
from resp_env.compilation_cache import configure as configure_compilation_cache
from training.data.cache import load_scene_set
from training.counterfactual.plots import plot_counterfactual_eval
from training.run_folder import write_json

CHANGES = ("swap", "yielder_selfish", "yielder_yielding", "passer_selfish", "passer_yielding")
MIN_DISTANCE_DROP = 0.1  # m: the yielding target


@dataclasses.dataclass(frozen=True)
class ConflictScene:
    """A conflict at the lead frame: the conflict, the slot rows of a scene holding both agents, their slots."""

    conflict: object  # .yielder, .passer (track indices), .t_pass (frame), .point (2,) world
    rows: np.ndarray  # (n_max,)
    slot_yielder: int
    slot_passer: int
    lead_s: float  # the replay starts this long before the passer reached the point in the recording


def crossing_conflicts(scene_set, lead_s: float, split: str | None = "test") -> tuple[dict, list[ConflictScene]]:
    """The labelled crossing conflicts of ``split`` (``training.oracle.conflicts.yield_conflicts``: the definition of
    ``--yield`` and ``resp eval oracle``) and, for each, a scene holding both agents (the cached one, else one
    built for the pair) at the longest lead in ``lead_s, lead_s - 0.5, .., 1 s`` at which both are observed:
    ``(labels.to_json(), scenes)``."""

    labels = yield_conflicts(scene_set, split=split)
    found: list = [None] * len(labels.conflicts)
    for lead in np.arange(lead_s, 1.0 - 1e-9, -0.5):
        for k, hit in enumerate(pair_scene_rows(scene_set, labels.conflicts, float(lead), split)):
            if found[k] is None and hit is not None:
                found[k] = (float(lead), hit)
    return labels.to_json(), [ConflictScene(c, np.asarray(f[1][0]).copy(), int(f[1][1]), int(f[1][2]), f[0])
                              for c, f in zip(labels.conflicts, found) if f is not None]


def conflict_replays(scene_set, scenes: list[ConflictScene], n_steps: int, source: str) -> list[ReplayScene]:
    """Replay scenes of the conflicts (routes over ``n_steps`` recorded steps); the yielder's and the passer's
    reference is the conflict point."""

    if not scenes:
        return []
    samples = materialize_rows(scene_set, np.stack([s.rows for s in scenes]), n_steps)
    out = []
    for k, cs in enumerate(scenes):
        sample = jax.tree_util.tree_map(lambda x, k=k: x[k], samples)
        replay = replay_from_sample(sample, row_labels(scene_set, cs.rows), DT, float(scene_set.config.desired_gain),
                                    f"{source}:conflict{k}", route_waypoints(n_steps),
                                    reference_frames=scene_set.config.horizon)
        point = np.asarray(world_to_ego(np.asarray(cs.conflict.point), np.asarray(sample.ego_origin), float(sample.ego_yaw)))
        reference = np.array(replay.reference, np.float64)
        reference[[cs.slot_yielder, cs.slot_passer]] = point
        out.append(dataclasses.replace(replay, reference=reference, reference_name="the conflict point"))
    return out


def desired_arrivals(replays: list[ReplayScene], policy, params, n_steps: int, key) -> list[list[float | None]]:
    """Per replay and slot: when the agent would reach its reference point (the conflict point for the pair)
    following its desired control alone from the replay's start (the replay's env, desired policy and road
    speeds, with the filter off: nobody yields), in s; ``None`` if not within the replay. Says which conflicts were
    contests (desired arrivals close together) and which were decided by the arrival order."""
    free = dataclasses.replace(params, use_filter=False)
    held = [with_road_speeds(r, policy_desired(policy, r)) for r in replays]  # the model's road, as in its replay
    worlds = run_worlds(held, FixedGammaPolicy(1.0), [[GammaChange.identity(r.n_slots)] for r in held], n_steps, key, free)
    out = []
    for replay, (traj,) in zip(held, worlds):
        arrival = agent_outcomes(traj, replay.dt, replay.reference)["arrival_s"]
        out.append([float(a) if np.isfinite(a) else None for a in arrival])
    return out


def conflict_changes(n: int, sy: int, sp: int, factor: float) -> list[GammaChange]:
    """The identity (factual) and the ``CHANGES`` of one conflict, in that order."""
    base = GammaChange.identity(n)
    return [base, base.with_swap(sy, sp), base.with_mode([sy], ABOVE, factor), base.with_mode([sy], BELOW, factor),
            base.with_mode([sp], ABOVE, factor), base.with_mode([sp], BELOW, factor)]


def _order(arrival_y: float, arrival_p: float) -> int:
    """+1: the passer reaches the point first, -1: the yielder does, 0: neither arrives (ties: the passer)."""
    if not np.isfinite(arrival_y) and not np.isfinite(arrival_p):
        return 0
    return 1 if arrival_p <= arrival_y or not np.isfinite(arrival_y) else -1


def _ci(values: np.ndarray, stat, n_boot: int, rng: np.random.Generator) -> tuple[float | None, float | None]:
    if len(values) == 0 or n_boot <= 0:
        return None, None
    boot = [stat(values[rng.integers(0, len(values), len(values))]) for _ in range(n_boot)]
    return float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))


def _share(flags, n_boot: int, rng) -> dict:
    flags = np.asarray(flags, float)
    lo, hi = _ci(flags, np.mean, n_boot, rng)
    return {"share": float(flags.mean()) if len(flags) else None, "ci_low": lo, "ci_high": hi, "n": int(len(flags))}


def _summary(values, n_boot: int, rng, censored=None) -> dict:
    finite = np.asarray([v for v in values if v is not None], float)
    lo, hi = _ci(finite, np.mean, n_boot, rng)
    out = {"mean": float(finite.mean()) if len(finite) else None, "median": float(np.median(finite)) if len(finite) else None,
           "ci_low": lo, "ci_high": hi, "n": int(len(finite)), "values": [None if v is None else float(v) for v in values]}
    if censored is not None:
        out["n_censored"] = int(np.sum(censored))
    return out


def _replay_record(replay: ReplayScene, cs: ConflictScene, worlds: list, filter_params, limit: float | None) -> dict:
    """Per-conflict numbers of every world (factual first)."""
    sy, sp = cs.slot_yielder, cs.slot_passer
    dt = replay.dt
    end_s = worlds[0].u_safe.shape[0] * dt
    present = np.asarray(replay.scene.present, bool)
    record = {"yielder": replay.labels[sy], "passer": replay.labels[sp], "t_pass_frame": int(cs.conflict.t_pass),
              "lead_s": cs.lead_s,
              "pair_row_binds": pair_row_binds(worlds[0], sy, sp, filter_params), "worlds": {}}
    factual = None
    for name, traj in zip(("factual",) + CHANGES, worlds):
        o = agent_outcomes(traj, dt, replay.reference)
        w = {"arrival_yielder_s": o["arrival_s"][sy], "arrival_passer_s": o["arrival_s"][sp],
             "order": _order(o["arrival_s"][sy], o["arrival_s"][sp]),
             "collision": bool(o["collision"][present].any()), "pair_min_distance": pair_gap(traj, sy, sp),
             "min_distance_yielder": float(o["min_distance"][sy]), "min_distance_passer": float(o["min_distance"][sp]),
             "above_speed_limit": bool(limit is not None and o["max_speed_component"][present].max() > limit + 1e-3),
             "against_route": bool(o["against_route"][present].any()),
             "off_route": bool(o["off_route"][present].any()),
             "max_off_route": float(o["max_off_route"][present].max()),
             "max_reverse_speed": float(o["max_reverse_speed"][present].max()),
             "max_speed_component": float(o["max_speed_component"][present].max()),
             # The gammas the filter used (means over the replay): whether the pair's gammas lie far enough apart
             # for the order rule to overturn its arrival gap (docs/filter.md, "Who yields").
             "gamma_mean_yielder": float(o["gamma_mean"][sy]), "gamma_mean_passer": float(o["gamma_mean"][sp])}
        if name == "factual":
            factual = w
        else:
            w["delay_yielder_s"], w["delay_yielder_censored"] = delay(factual["arrival_yielder_s"], w["arrival_yielder_s"], end_s)
            w["delay_passer_s"], w["delay_passer_censored"] = delay(factual["arrival_passer_s"], w["arrival_passer_s"], end_s)
            if name != "swap":
                who, mode = name.split("_")
                slot = sy if who == "yielder" else sp
                reference = np.ones(replay.n_slots, bool)
                reference[slot] = False
                w["mode_holds"] = mode_holds(traj.gamma, traj.acted, slot, mode, reference)
                w["changed_agent_min_distance_change"] = float(o["min_distance"][slot] - factual[f"min_distance_{who}"])
        record["worlds"][name] = {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in w.items()}
    return record


def weight_ratios(records: list[dict], beta1: float) -> dict:
    """How far apart the factual replays' two filter weights were: per conflict ``w = gamma + beta1`` of the
    yielder's and the passer's replay-mean gammas (the weight decides the crossing order and each agent's share of
    a binding row, ``resp_env.conflict_point.order_key``): the passer's over the yielder's (``median``, ``p10``,
    ``p90``), the larger over the smaller (``median_spread``) and the share of conflicts whose larger weight is at
    least 10 times the smaller (``share_decade``: what overturns about ``order_time_per_decade`` seconds of arrival
    advantage). Near 1 everywhere, no gamma change decides an order."""
    pairs = np.array([[r["worlds"]["factual"]["gamma_mean_yielder"], r["worlds"]["factual"]["gamma_mean_passer"]]
                      for r in records], float).reshape(-1, 2) + beta1
    if pairs.size == 0:
        return {"n": 0}
    ratio = pairs[:, 1] / pairs[:, 0]
    spread = np.maximum(ratio, 1.0 / ratio)
    return {"n": int(len(ratio)), "median": float(np.median(ratio)), "p10": float(np.percentile(ratio, 10)),
            "p90": float(np.percentile(ratio, 90)), "median_spread": float(np.median(spread)),
            "share_decade": float(np.mean(spread >= 10.0)), "beta1": float(beta1)}


def summarise(records: list[dict], n_boot: int, seed: int) -> tuple[dict, dict]:
    """``(factual, changes)`` sections of ``counterfactual.json`` from the per-conflict records."""
    rng = np.random.default_rng(seed)
    fw = [r["worlds"]["factual"] for r in records]
    binds = np.array([r["pair_row_binds"] for r in records], bool)
    determined_f = np.array([w["order"] != 0 for w in fw])
    factual = {"order_matches_recording": _share([w["order"] == 1 for w, d in zip(fw, determined_f) if d], n_boot, rng),
               "order_undetermined": int((~determined_f).sum()),
               "pair_row_binds": _share(binds, n_boot, rng),
               "collision": _share([w["collision"] for w in fw], n_boot, rng),
               "above_speed_limit": int(sum(w["above_speed_limit"] for w in fw)),
               "against_route": int(sum(w["against_route"] for w in fw)),
               "off_route": int(sum(w["off_route"] for w in fw))}
    changes = {}
    for name in CHANGES:
        cw = [r["worlds"][name] for r in records]
        both = [k for k in range(len(records)) if fw[k]["order"] != 0 and cw[k]["order"] != 0]
        flips = np.array([cw[k]["order"] != fw[k]["order"] for k in both], bool)
        b = binds[both] if both else np.zeros(0, bool)
        entry = {
            "n": len(records),
            "order_flip": _share(flips, n_boot, rng),
            "order_flip_binding": _share(flips[b], n_boot, rng),
            "order_flip_not_binding": _share(flips[~b], n_boot, rng),
            "order_undetermined": len(records) - len(both),
            "collision": {**_share([w["collision"] for w in cw], n_boot, rng),
                          "n_new": int(sum(w["collision"] and not f["collision"] for w, f in zip(cw, fw)))},
            "delay_s": {who: _summary([w[f"delay_{who}_s"] for w in cw], n_boot, rng,
                                      [w[f"delay_{who}_censored"] for w in cw]) for who in ("yielder", "passer")},
            "min_distance": {
                "pair_factual": _summary([f["pair_min_distance"] for f in fw], n_boot, rng),
                "pair_counterfactual": _summary([w["pair_min_distance"] for w in cw], n_boot, rng),
                "pair_change": _summary([w["pair_min_distance"] - f["pair_min_distance"] for w, f in zip(cw, fw)],
                                        n_boot, rng),
            },
            "above_speed_limit": int(sum(w["above_speed_limit"] for w in cw)),
            "against_route": int(sum(w["against_route"] for w in cw)),
            "off_route": int(sum(w["off_route"] for w in cw)),
            "off_route_beyond_factual": int(sum(w["max_off_route"] > f["max_off_route"] + 1.0 for w, f in zip(cw, fw))),
        }
        for part in entry["min_distance"].values():
            part.pop("values")
        if name != "swap":
            holds = [w["mode_holds"] for w in cw if w["mode_holds"] is not None]
            drops = [w["changed_agent_min_distance_change"] for w in cw]
            entry["mode_holds"] = {"share_of_replays": float(np.mean([h == 1.0 for h in holds])) if holds else None,
                                   "min_share_of_steps": float(min(holds)) if holds else None, "n": len(holds)}
            entry["min_distance"]["changed_agent_change"] = {
                "min": float(min(drops)) if drops else None,
                "n_drop_over_0.1m": int(sum(d < -MIN_DISTANCE_DROP for d in drops))}
        changes[name] = entry
    return factual, changes


def evaluate_counterfactuals(run: str, cache: str, out: str | Path, lead_s: float = 3.0, n_steps: int = 120,
                             factor: str | float = "10", max_conflicts: int = 0, batch: int = 16,
                             n_bootstrap: int = 1000, n_slots: int = 6, seed: int = 0, split: str = "test") -> dict:
    """Everything ``resp eval counterfactual`` does; returns what it writes to ``OUT/counterfactual.json``."""

    configure_compilation_cache()  # on already since `import resp_env`; idempotent
    setting = parse_gamma(f"x{factor}" if str(factor)[:1] not in "x/" else str(factor))
    if n_steps < 1 or batch < 1 or lead_s <= 0:
        raise ValueError(f"--steps and --batch must be >= 1 and --lead > 0, got {n_steps}, {batch}, {lead_s}")
    started = time.perf_counter()
    with phase("load the cache, the policy and the conflicts"):
        scene_set = load_scene_set(cache)
        policy = load_policy(run, n_slots, joint=True)
        if policy.action_mode != "responsibility":
            raise ValueError(f"--run {run} chooses controls, not gamma: a counterfactual needs a responsibility policy")
        if split not in ("test", "all"):
            raise ValueError(f"--split must be test or all, got {split!r}")
        labels, scenes = crossing_conflicts(scene_set, lead_s, None if split == "all" else split)
        n_observed = len(scenes)
        if max_conflicts > 0:
            scenes = scenes[:max_conflicts]
        replays = conflict_replays(scene_set, scenes, n_steps, Path(cache).name)
    if not replays:
        raise ValueError(f"{cache}: no crossing conflict of the test split has both agents observed {lead_s:g} s "
                         "before the passer reaches the conflict point")
    params = replay_params(replays[0], policy, n_steps)
    objective = objective_of(params.filter)
    limit = speed_limit(params)
    key = jax.random.PRNGKey(seed)
    records, timing = [], {}
    for start in progress_bar(range(0, len(replays), batch), desc="conflict batches"):
        chunk = replays[start:start + batch]
        cs_chunk = scenes[start:start + batch]
        padded = chunk + [chunk[-1]] * (batch - len(chunk))  # one compiled shape for every batch
        changes = [conflict_changes(r.n_slots, cs.slot_yielder, cs.slot_passer, setting.value)
                   for r, cs in zip(padded, cs_chunk + [cs_chunk[-1]] * (batch - len(chunk)))]
        t0 = time.perf_counter()
        worlds = run_worlds(padded, policy, changes, n_steps, key, params)
        timing.setdefault("first_batch_s", time.perf_counter() - t0)
        alone = desired_arrivals(padded, policy, params, n_steps, key)
        for replay, cs, w, arrival in zip(chunk, cs_chunk, worlds, alone):
            record = _replay_record(replay, cs, w, params.filter, limit)
            t_y, t_p = arrival[cs.slot_yielder], arrival[cs.slot_passer]
            record["desired_arrival_s"] = {"yielder": t_y, "passer": t_p,
                                           "gap_s": None if t_y is None or t_p is None else t_y - t_p}
            records.append(record)
    factual, change_report = summarise(records, n_bootstrap, seed)
    gaps = np.array([r["desired_arrival_s"]["gap_s"] for r in records if r["desired_arrival_s"]["gap_s"] is not None])
    factual["desired_arrival_gap_s"] = {  # yielder minus passer, each alone from the replay's start
        "n": int(gaps.size), **({} if gaps.size == 0 else {
            "median": float(np.median(gaps)), "p10": float(np.percentile(gaps, 10)), "p90": float(np.percentile(gaps, 90)),
            "share_within_1s": float(np.mean(np.abs(gaps) <= 1.0))})}
    factual["weight_ratio"] = weight_ratios(records, objective.beta1)
    timing["total_s"] = time.perf_counter() - started
    report = {
        "config": {"run": str(run), "run_name": Path(str(run)).name, "data": str(cache), "data_name": Path(cache).stem,
                   "split": split, "lead_s": lead_s,
                   "leads_used": {f"{lead:g}": int(sum(cs.lead_s == lead for cs in scenes))
                                  for lead in sorted({cs.lead_s for cs in scenes}, reverse=True)},
                   "steps": n_steps, "dt": replays[0].dt, "factor": setting.value,
                   "seed": seed, "bootstrap": n_bootstrap, "n_slots": n_slots, "objective": objective.to_json(),
                   "speed_limit": limit, "policy_gamma_range": list(policy_gamma_range(params)),
                   "conflicts": "labelled crossing conflicts (training.oracle.conflicts, the definition "
                                "of `resp eval transformer --yield` and `resp eval oracle`)",
                   "reference": "the conflict point (arrival: first time the agent's progress along its route reaches "
                                "the point's)",
                   "changes": list(CHANGES)},
        "n_conflicts": {"labelled": labels["n_kept"], "observed_at_lead": n_observed, "replayed": len(records)},
        "labels": labels,
        "factual": factual,
        "changes": change_report,
        "per_conflict": records,
        "timing": timing,
    }
    out = Path(out)
    with phase("write counterfactual.json and counterfactual.png"):
        write_json(out / "counterfactual.json", report)
        plot_counterfactual_eval(out / "counterfactual.png", report)
    return report


def _format_weights(w: dict) -> str:
    if not w.get("n"):
        return "filter weights: no conflict"
    return (f"filter weights (gamma + beta1), passer / yielder: median {w['median']:.3g} [p10 {w['p10']:.3g}, p90 "
            f"{w['p90']:.3g}]; a decade apart in {100 * w['share_decade']:.0f}% of conflicts")


def format_report(report: dict) -> str:
    """A short text table of the report."""
    f = report["factual"]
    lines = [f"{report['config']['data_name']}: {report['n_conflicts']['replayed']} conflicts replayed "
             f"(of {report['n_conflicts']['labelled']}), objective {report['config']['objective']['name']}",
             f"factual: order as recorded {_fmt(f['order_matches_recording'])}, pair row binds "
             f"{_fmt(f['pair_row_binds'])}, collisions {_fmt(f['collision'])}",
             _format_weights(f.get("weight_ratio", {"n": 0})),
             "| change | order flip [95% CI] | collisions | yielder delay (s) | passer delay (s) | mode holds |",
             "|---|---|---|---|---|---|"]
    for name, c in report["changes"].items():
        holds = c.get("mode_holds", {}).get("share_of_replays")
        lines.append(f"| {name} | {_fmt(c['order_flip'])} | {_fmt(c['collision'])} | {_num(c['delay_s']['yielder']['mean'])} "
                     f"| {_num(c['delay_s']['passer']['mean'])} | {'-' if holds is None else f'{100 * holds:.0f}%'} |")
    return "\n".join(lines)


def _num(x) -> str:
    return "n/a" if x is None else f"{x:+.2f}"


def _fmt(share: dict) -> str:
    if share["share"] is None:
        return "n/a (n=0)"
    ci = "" if share["ci_low"] is None else f" [{share['ci_low']:.2f}, {share['ci_high']:.2f}]"
    return f"{share['share']:.2f}{ci} (n={share['n']})"
