"""Counterfactual responsibility: replay a recorded scene with some agents' gamma changed, and compare.

Scenes come from ``training.counterfactual.replay_scene`` (``CACHE:INDEX`` or a scene file); what changes from
``training.counterfactual.modes`` (modes relative to the scene, ``--gamma``, ``--swap``); the outcomes from
``training.counterfactual.outcomes``; figures from ``training.counterfactual.plots``. ``resp eval
counterfactual`` (``training.counterfactual.evaluate``) runs the same replays over the conflicts of a test split.

Factual and counterfactual: both start from ``reset`` of the same scene with the same key and run the same
policy (a checkpoint: gamma drawn from its prior every step for all agents jointly, from the scene seen by its
first slot, the recorded ego, as the model was trained; or ``fixed:VALUE``). The *factual* replay is the
simulator's replay with the policy's own gamma for everyone, not the recording; a *counterfactual* changes the
gammas of some agents every step (``ChangedGammaPolicy``). All worlds of a scene run in one vmapped, jitted call
whose changes are arrays, so an unchanged counterfactual reproduces the factual replay exactly and a new mode,
agent or factor reuses the compiled replay. Agents stay after a collision (``terminate_on_collision=False``) so
that every agent is compared over the whole replay.

The replay's env: the scene's dt, the policy's desired policy (``policy_desired``: a model's own, with its gain;
linear feedback at the scene's gain for a policy of no model; a road profile's speeds looked up at the start,
``with_road_speeds``), no arrivals, the policy's filter (``policy_filter``) and the env's
default speed limit (``EnvParams.speed_limit`` where the env declares one: enforced in its step). The policy's
own gammas are clipped into the env's usual gamma range (``EnvParams().gamma_action_range``) before a change is
applied, exactly as a plain closed-loop run would clip them; the replay's gamma range is ``MAX_FACTOR`` times
wider so that a selfish agent can sit above the top of that range.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from agents.policies import ResponsibilityCVAEPolicy
from resp_env.env import reset
from resp_env.desired import DesiredPolicy
from resp_env.env_types import EnvParams
from resp_env.gamma_sampler import GammaSampler
from resp_env.rollout import Trajectory
from training.counterfactual.modes import (
    ABSOLUTE,
    MAX_FACTOR,
    MODES,
    ChangedGammaPolicy,
    GammaChange,
    GammaMapPolicy,
    Objective,
    mode_holds,
    mode_setting,
    objective_of,
    parse_gamma,
    stack_changes,
)
from training.counterfactual.outcomes import agent_outcomes, delay
from training.progress import phase
from training.counterfactual.replay_scene import ReplayScene, load_replay_scene
from training.run_folder import write_json
from resp_env.rollout import replay_worlds
from agents.policies import load_policy
from resp_env.compilation_cache import configure as configure_compilation_cache
from training.counterfactual.plots import animate_side_by_side, plot_side_by_side

WORLD_MULTIPLE = 6  # replays run in batches of a multiple of this: 1 + the eval's 5 changes
DEFAULT_STEPS = 60  # 6 s: twice the cache's 3 s horizon, so a delay of up to 3 s at the path's end is measured


# -- running -----------------------------------------------------------------------------------------------------
def policy_filter(policy):
    """The filter the policy acts with: its own (``policy.filter_params``: the checkpoint's whole filter), else
    (a policy of no model) the env's default filter."""
    return policy.filter_params or EnvParams().filter


def policy_desired(policy, replay: ReplayScene) -> DesiredPolicy:
    """The desired policy the replay's agents follow: the policy's own (``policy.desired``: the checkpoint's, as the
    model was trained), else (a policy of no model) linear feedback at the scene's gain."""
    return policy.desired or DesiredPolicy("linear_feedback", replay.desired_gain)


def with_road_speeds(replay: ReplayScene, desired: DesiredPolicy) -> ReplayScene:
    """``replay`` with each agent's target speed from ``desired``'s road profile, looked up once at its start
    (world position and the heading to its first waypoint), where the policy has one; else unchanged. A replay
    holds its speeds (the scene's frame is not the world's, so the env cannot look the road up as it drives)."""
    if desired.profile is None:
        return replay
    scene = replay.scene
    speed = np.hypot(*np.asarray(scene.states, np.float64)[:, 2:].T)
    road = desired.profile.desired_speed(replay.world_positions(), replay.world_headings(), speed, np.zeros_like(speed))
    road = np.where(np.asarray(scene.present), road, 0.0).astype(np.float32)
    return dataclasses.replace(replay, scene=dataclasses.replace(scene, desired_speed=road))


def replay_params(replay: ReplayScene, policy, n_steps: int) -> EnvParams:
    """Env settings of a replay (module docstring); the desired policy's road, if any, is in the scene's speeds
    (``with_road_speeds``)."""
    base = policy_filter(policy)
    wide = dataclasses.replace(base, gamma_max=base.gamma_max * MAX_FACTOR)
    return EnvParams(
        dt=replay.dt, horizon=n_steps, max_agents=replay.n_slots, filter=wide, action_mode="responsibility",
        desired=policy_desired(policy, replay).without_profile(),
        gamma=GammaSampler(kind="fixed", value=1.0), gamma_action_range=wide.gamma_range,
        terminate_on_collision=False, arrivals=None,
    )


def policy_gamma_range(params: EnvParams) -> tuple[float, float]:
    """The range a plain closed-loop run clips the policy's gammas into (the replay's filter, usual ceiling)."""
    return params.filter.gamma_floor, params.filter.gamma_max / MAX_FACTOR


class _ClippedPolicy(GammaMapPolicy):
    low: float = eqx.field(static=True)
    high: float = eqx.field(static=True)

    def transform(self, gamma, state):
        return jnp.clip(gamma, self.low, self.high)


@eqx.filter_jit
def _run_batch(key, scenes, recorded, policy, changes, objective, params, n_steps):
    """Episodes of a flat batch: scene b (leading axis of ``scenes``/``recorded``) under ``changes[b] (N,)``, one
    key for all (``resp_env.rollout.replay_worlds``): a time-major ``Trajectory`` ``(T, B, ...)``."""
    clipped = _ClippedPolicy(policy, *policy_gamma_range(params))
    return replay_worlds(key, params, scenes, lambda change: ChangedGammaPolicy(clipped, change, objective), changes,
                         n_steps, recorded)


def _to_jax(tree):
    return jax.tree_util.tree_map(jnp.asarray, tree)


def run_worlds(replays: list[ReplayScene], policy, changes: list[list[GammaChange]], n_steps: int, key: jax.Array,
               params: EnvParams | None = None) -> list[list[Trajectory]]:
    """Replays ``(T, N, ...)`` of each scene under each of its changes (same number per scene; same shapes for
    every scene). The first change of a scene is usually its identity (the factual world). The flat batch is
    padded to a multiple of ``WORLD_MULTIPLE``, so a single counterfactual (2 worlds) and an evaluation batch of
    one conflict (6 worlds) share one compiled replay."""
    params = replay_params(replays[0], policy, n_steps) if params is None else params
    replays = [with_road_speeds(r, policy_desired(policy, r)) for r in replays]
    objective = objective_of(params.filter)
    n_worlds = len(changes[0])
    if any(len(c) != n_worlds for c in changes):
        raise ValueError("every scene needs the same number of changes")
    flat = [r for r in replays for _ in range(n_worlds)]
    flat_changes = [c for per_scene in changes for c in per_scene]
    pad = -len(flat) % WORLD_MULTIPLE  # one compiled batch size for `resp counterfactual` and the eval's worlds
    flat, flat_changes = flat + flat[-1:] * pad, flat_changes + flat_changes[-1:] * pad
    stack = lambda trees: jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *trees)  # noqa: E731
    scenes = stack([r.scene for r in flat])
    recorded = None if replays[0].history is None else stack([r.history for r in flat])
    batch = stack_changes(flat_changes)
    out = _run_batch(key, _to_jax(scenes), None if recorded is None else _to_jax(recorded), policy, _to_jax(batch),
                     objective, params, n_steps)
    out = jax.tree_util.tree_map(np.asarray, out)
    return [[jax.tree_util.tree_map(lambda x, b=s * n_worlds + w: x[:, b], out) for w in range(n_worlds)]
            for s in range(len(replays))]


def run_counterfactual(replay: ReplayScene, policy, change: GammaChange, n_steps: int, key: jax.Array,
                       params: EnvParams | None = None) -> tuple[Trajectory, Trajectory]:
    """Factual and counterfactual replays ``(T, N, ...)`` of one scene under ``change``."""
    (factual, counterfactual), = run_worlds([replay], policy, [[GammaChange.identity(replay.n_slots), change]],
                                            n_steps, key, params)
    return factual, counterfactual


def posterior_gamma(replay: ReplayScene, policy, params: EnvParams, key: jax.Array) -> np.ndarray:
    """Each agent's gamma ``(N,)`` drawn from the learned posterior q(z | s, u) given the recorded controls at T."""
    if not isinstance(policy, ResponsibilityCVAEPolicy):
        raise ValueError("--mode posterior needs a learned responsibility checkpoint as --policy")
    if replay.control is None:
        raise ValueError(f"{replay.source}: the scene has no observed control, which --mode posterior needs")
    state, _ = reset(key, params, _to_jax(with_road_speeds(replay, policy_desired(policy, replay)).scene))
    carry = policy.init(state, params, None if replay.history is None else _to_jax(replay.history))
    return np.asarray(policy.posterior_gamma(jax.random.fold_in(key, 7), state, carry, params,
                                             jnp.asarray(replay.control)))


# -- comparison --------------------------------------------------------------------------------------------------
def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def compare(replay: ReplayScene, factual: Trajectory, counterfactual: Trajectory, altered: np.ndarray) -> dict:
    """JSON-able comparison: per agent (by label) and for the scene (``training.counterfactual.outcomes``)."""
    dt = replay.dt
    f = agent_outcomes(factual, dt, replay.reference)
    c = agent_outcomes(counterfactual, dt, replay.reference)
    end_s = factual.u_safe.shape[0] * dt
    present = np.asarray(replay.scene.present, bool)
    keys = ("min_distance", "collision", "distance_travelled", "control_effort", "deviation", "gamma_mean",
            "max_speed", "max_speed_component", "max_reverse_speed", "max_off_route", "against_route", "off_route",
            "arrival_s")

    def outcome(o, i):
        return {k: (bool(o[k][i]) if o[k].dtype == bool else _finite(o[k][i])) for k in keys}

    agents = {}
    for i in np.flatnonzero(present):
        delay_s, censored = delay(f["arrival_s"][i], c["arrival_s"][i], end_s)
        agents[replay.labels[i]] = {"slot": int(i), "altered": bool(altered[i]), "factual": outcome(f, i),
                                    "counterfactual": outcome(c, i), "delay_s": delay_s, "delay_censored": censored,
                                    "min_distance_change": _finite(c["min_distance"][i] - f["min_distance"][i])}

    def scene_outcome(traj, o):
        return {"min_distance": _finite(np.min(o["min_distance"][present], initial=np.inf)),
                "collision": bool(o["collision"][present].any()),
                "max_speed_component": float(o["max_speed_component"][present].max(initial=0.0)),
                "against_route": int(o["against_route"][present].sum()),
                "off_route": int(o["off_route"][present].sum()),
                "slack_max": float(np.max(traj.slack)), "slack_sum": float(np.sum(traj.slack)),
                "filter_fallbacks": int(np.sum(traj.filter_fallback))}

    return {"agents": agents, "scene": {"factual": scene_outcome(factual, f), "counterfactual": scene_outcome(counterfactual, c)},
            "reference": replay.reference_name}


def speed_limit(params: EnvParams) -> float | None:
    """The env's speed limit (m/s per component) if it declares one."""
    return getattr(params, "speed_limit", None)


# -- the command -------------------------------------------------------------------------------------------------
def slot_of(replay: ReplayScene, name: str) -> int:
    """Slot of agent ``name``; unknown names raise ``ValueError`` listing the scene's agents."""
    known = [label for label in replay.labels if label]
    if name not in known:
        raise ValueError(f"agent {name!r} is not in scene {replay.source}; its agents are {', '.join(known)}")
    return replay.labels.index(name)


def build_change(replay: ReplayScene, agents: list[str], mode: str, gamma: str | None, swap: list[str] | None,
                 objective: Objective, posterior: np.ndarray | None = None) -> tuple[GammaChange, dict]:
    """The ``GammaChange`` of a ``resp counterfactual`` call and a JSON-able description of it."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    change = GammaChange.identity(replay.n_slots)
    rules: dict[str, str] = {}
    if swap:
        if len(swap) != 2 or swap[0] == swap[1]:
            raise ValueError(f"--swap takes two different agents, got {' '.join(swap)}")
        a, b = slot_of(replay, swap[0]), slot_of(replay, swap[1])
        change = change.with_swap(a, b)
        rules.update({swap[0]: f"swapped with {swap[1]}", swap[1]: f"swapped with {swap[0]}"})
    slots = [slot_of(replay, name) for name in agents]
    if mode == "posterior":
        if gamma is not None:
            raise ValueError("--gamma has no meaning with --mode posterior (gamma comes from the posterior)")
        for name, i in zip(agents, slots):
            change = change.with_mode([i], ABSOLUTE, float(posterior[i]))
            rules[name] = f"posterior draw {float(posterior[i]):.4g}, held for the replay"
    elif slots:
        setting = None if gamma is None else parse_gamma(gamma)
        code, value = mode_setting(mode, setting, objective)
        change = change.with_mode(slots, code, value)
        for name in agents:
            rules[name] = (f"{mode}: gamma {value:g} at every step" if code == ABSOLUTE else
                           f"{mode}: weight {'x' if mode == 'selfish' else '/'}{value:g} of the "
                           f"{'largest' if mode == 'selfish' else 'smallest'} other agent's, every step")
    return change, rules


def counterfactual_command(scene: str, agents: list[str], gamma: str | None, mode: str, policy_spec: str,
                           n_steps: int, seed: int, out: str | Path, n_slots: int = 6, time_warm: bool = False,
                           swap: list[str] | None = None) -> dict:
    """Everything ``resp counterfactual`` does; returns the summary written to ``OUT/summary.json``."""
    configure_compilation_cache()  # on already since `import resp_env`; idempotent
    if n_steps < 1:
        raise ValueError(f"--steps must be >= 1, got {n_steps}")
    if not agents and not swap:
        raise ValueError("name the agents to change: --agent NAME (with --mode) and/or --swap A B")
    if gamma is not None and mode != "posterior":
        parse_gamma(gamma)  # a bad value fails before anything is loaded
    with phase("load scene and policy"):
        replay = load_replay_scene(scene, route_frames=n_steps)
        policy = load_policy(policy_spec, n_slots, joint=True)
    if policy.action_mode != "responsibility":
        raise ValueError(f"--policy {policy_spec} chooses controls, not gamma: a counterfactual needs a responsibility "
                         "policy (a responsibility checkpoint or fixed:VALUE)")
    params = replay_params(replay, policy, n_steps)
    objective = objective_of(params.filter)
    key = jax.random.PRNGKey(seed)
    posterior = None
    if mode == "posterior" and agents:
        with phase("gamma from the posterior"):
            posterior = posterior_gamma(replay, policy, params, key)
    change, rules = build_change(replay, agents, mode, gamma, swap, objective, posterior)
    altered = change.altered
    start = time.perf_counter()
    with phase("compile and run both replays"):
        factual, cf = run_counterfactual(replay, policy, change, n_steps, key, params)
    timing = {"first_call_s": time.perf_counter() - start}
    if time_warm:
        start = time.perf_counter()
        run_counterfactual(replay, policy, change, n_steps, key, params)
        timing["warm_call_s"] = time.perf_counter() - start
    out = Path(out)
    comparison = compare(replay, factual, cf, altered)
    reference = np.asarray(~altered)
    for name in agents:
        if mode in ("selfish", "yielding"):
            i = replay.labels.index(name)
            comparison["agents"][name]["mode_holds"] = mode_holds(cf.gamma, cf.acted, i, mode, reference)
    summary = {
        "config": {"scene": scene, "agents": agents, "mode": mode, "gamma": gamma, "swap": swap, "policy": policy_spec,
                   "steps": n_steps, "seed": seed, "n_slots": n_slots, "dt": replay.dt,
                   "objective": objective.to_json(), "speed_limit": speed_limit(params),
                   "changes": rules, "reference": replay.reference_name,
                   "factual": "the simulator's replay of the scene with the policy's own gamma for every agent"},
        **comparison,
        "timing": timing,
    }
    what = "; ".join(f"{name}: {rule}" for name, rule in rules.items())
    with phase("plot comparison.png and counterfactual.gif"):
        plot_side_by_side(out / "comparison.png", replay, factual, cf, altered, f"{Path(replay.source).name}: {what}")
        animate_side_by_side(out / "counterfactual.gif", replay, factual, cf)
    write_json(out / "summary.json", summary)
    return summary
