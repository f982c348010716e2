"""Closed-loop simulation of a policy (``agents.policies``) on a registered scenario: metrics, plots, animation.

``simulate(...)`` runs ``episodes`` batched episodes of ``steps`` steps (episode e's key is
``split(PRNGKey(seed), episodes)[e]``; episodes go in jitted chunks of ``batch``, the last one padded by
repetition so one shape is compiled) and writes to ``OUT``:

- ``metrics.json``: ``config`` (everything that defines the run, seed included), ``safety`` (collisions,
  min distance, slack), ``efficiency`` (time to exit, mean speed), ``deviation`` (from the desired controls) and
  ``gamma`` statistics, ``timing``;
- ``summary.png``: clearance over time, time-to-exit, speed and gamma (or, for control policies, deviation)
  histograms;
- ``episode.gif``: episode 0, discs coloured by the gamma applied.

Agents are identified per episode by ``agent_id`` (slots are reused by arrivals). Time to exit counts from the
agent's first step to the step it passes its exit (agents still inside at the end are "not exited"). Statistics
over agent-steps use the steps an agent acted in. A responsibility policy runs through the env's filter with the
policy's ``beta1``/``beta2``; the direct-control baseline runs with the filter off (it is the unfiltered
baseline), so its slack is 0 by construction; ``desired`` requests the desired controls and is filtered with the
scenario's sampled gamma.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
from training.progress import first_compiles

from agents.policies import DirectControlPolicy, load_policy
from resp_env.desired import DesiredPolicy
from resp_env.rollout import Trajectory, rollout_episodes
from scenarios.registry import make_scenario
from training.run_folder import save_figure, write_json
from training.run_folder import new_figure
from resp_env.render import SceneRenderer, write_gif

COLLISION_EPS = 0.0


@eqx.filter_jit
def _run_chunk(env_keys, params, scenario, policy, n_steps):
    return rollout_episodes(env_keys, params, scenario, policy, n_steps)[1]


def scenario_desired(own: DesiredPolicy | None, scenario_default: DesiredPolicy) -> DesiredPolicy:
    """The desired policy a policy acts through in a simulated scenario: its own (a model's, as trained: name,
    gain, learned model) without a road profile (a profile is a recorded map's road, not the scenario's: the
    scenario's agents keep their own target speeds), else the scenario's."""
    if own is None:
        return scenario_default
    return own.without_profile()


def run_episodes(params, scenario, policy, episodes: int, seed: int, steps: int, batch: int,
                 progress: bool = True) -> Trajectory:
    """All episodes as one NumPy ``Trajectory`` ``(T, episodes, ...)``."""
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    size = min(batch, episodes)
    parts = []
    for start in first_compiles(range(0, episodes, size), "episodes", progress):
        index = np.arange(start, start + size) % episodes
        traj = _run_chunk(keys[index], params, scenario, policy, steps)
        valid = min(size, episodes - start)
        parts.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[:, :valid], traj))
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs, axis=1), *parts)


def _stats(values: np.ndarray) -> dict:
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {"count": 0, "mean": None, "std": None, "min": None, "p5": None, "p50": None, "p95": None, "max": None}
    p5, p50, p95 = np.percentile(values, [5, 50, 95])
    return {"count": int(values.size), "mean": float(values.mean()), "std": float(values.std()), "min": float(values.min()),
            "p5": float(p5), "p50": float(p50), "p95": float(p95), "max": float(values.max())}


def agent_episodes(traj: Trajectory) -> dict[str, np.ndarray]:
    """Per (episode, agent) records: ``entry`` step, ``exit`` step (-1 if not exited), ``collided``."""
    acted = np.asarray(traj.acted)  # (T, B, N)
    ids = np.asarray(traj.agent_id)[:-1]  # agent of each slot at the start of step t
    n_steps, n_envs, _ = acted.shape
    episode = np.broadcast_to(np.arange(n_envs)[None, :, None], acted.shape)
    step = np.broadcast_to(np.arange(n_steps)[:, None, None], acted.shape)
    key = (episode * (ids.max(initial=0) + 1) + ids)[acted]
    unique, inverse = np.unique(key, return_inverse=True)
    entry = np.full(len(unique), n_steps)
    np.minimum.at(entry, inverse, step[acted])
    exit_step = np.full(len(unique), -1)
    np.maximum.at(exit_step, inverse, np.where(np.asarray(traj.arrived)[acted], step[acted], -1))
    collided = np.zeros(len(unique), bool)
    np.logical_or.at(collided, inverse, np.asarray(traj.collided)[acted])
    return {"entry": entry, "exit": exit_step, "collided": collided}


def compute_metrics(traj: Trajectory, dt: float, responsibility: bool) -> dict:
    """The ``safety``, ``efficiency``, ``deviation`` and ``gamma`` sections of ``metrics.json``."""
    acted = np.asarray(traj.acted)
    min_distance = np.asarray(traj.min_distance)  # (T, B)
    has_pair = min_distance < 1e5  # NO_PAIR_DISTANCE where fewer than two agents
    episode_min = np.where(has_pair, min_distance, np.inf).min(axis=0)
    slack = np.asarray(traj.slack)
    records = agent_episodes(traj)
    exited = records["exit"] >= 0
    time_to_exit = (records["exit"] - records["entry"] + 1)[exited] * dt
    speed = np.linalg.norm(np.asarray(traj.states)[:-1, ..., 2:], axis=-1)[acted]
    dev = np.linalg.norm(np.asarray(traj.u_safe) - np.asarray(traj.u_des), axis=-1)[acted]
    collisions_per_episode = np.asarray(traj.collided).any(axis=2).any(axis=0)
    safety = {
        "agents": int(len(records["entry"])),
        "agents_collided": int(records["collided"].sum()),
        "collision_rate_per_agent": float(records["collided"].mean()) if len(records["entry"]) else 0.0,
        "episodes_with_collision": int(collisions_per_episode.sum()),
        "min_distance": _stats(episode_min),
        "min_distance_overall": float(episode_min.min()) if np.isfinite(episode_min).any() else None,
        "slack": _stats(slack),
        "slack_steps_fraction": float((slack > 1e-6).mean()),
        # Environment steps whose filter solve was re-solved / replaced by the safe fallback (resp_env.filter).
        "filter_resolved_steps": int(np.asarray(traj.filter_resolved).sum()),
        "filter_fallback_steps": int(np.asarray(traj.filter_fallback).sum()),
    }
    efficiency = {
        "agents_exited": int(exited.sum()),
        "exit_fraction": float(exited.mean()) if len(exited) else 0.0,
        "time_to_exit_s": _stats(time_to_exit),
        "mean_speed": _stats(speed),
    }
    deviation = {"norm": _stats(dev), "squared_mean": float(np.mean(dev**2)) if dev.size else None}
    gamma = _stats(np.asarray(traj.gamma)[acted]) if responsibility else None
    return {"safety": safety, "efficiency": efficiency, "deviation": deviation, "gamma": gamma,
            "_series": {"episode_min": episode_min, "time_to_exit": time_to_exit, "speed": speed, "deviation": dev,
                        "min_distance": np.where(has_pair, min_distance, np.nan)}}


def plot_summary(path: Path, traj: Trajectory, series: dict, dt: float, responsibility: bool, title: str) -> None:
    fig, axes = new_figure(2, 2, figsize=(10, 7))
    t = (np.arange(series["min_distance"].shape[0]) + 1) * dt
    ax = axes[0, 0]
    with np.errstate(all="ignore"):
        ax.plot(t, np.nanmedian(series["min_distance"], axis=1), label="median over episodes")
        ax.plot(t, np.nanmin(series["min_distance"], axis=1), label="min over episodes")
    ax.axhline(0.0, color="crimson", lw=0.8)
    ax.set(xlabel="time (s)", ylabel="min clearance (m)", title="safety")
    ax.legend(fontsize=8)
    exits = series["time_to_exit"]
    if len(exits):
        axes[0, 1].hist(exits, bins=20, color="C1")
        axes[0, 1].set(xlabel="time to exit (s)", ylabel="agents", title=f"exited: {len(exits)}")
    else:  # nobody reached the exit within the episodes: plot speed over time instead of an empty histogram
        speeds = np.linalg.norm(np.asarray(traj.states)[:-1, ..., 2:], axis=-1)  # the state each step acts from
        moving = np.where(np.asarray(traj.acted), speeds, np.nan)
        with np.errstate(all="ignore"):
            axes[0, 1].plot(t[: moving.shape[0]], np.nanmean(moving, axis=(1, 2))[: t.shape[0]], color="C1",
                            label="mean over agents and episodes")
        axes[0, 1].set(xlabel="time (s)", ylabel="speed (m/s)", title="no agent exited: speed over time")
        axes[0, 1].legend(fontsize=8)
    axes[1, 0].hist(series["speed"], bins=30, color="C2")
    axes[1, 0].set(xlabel="speed (m/s)", ylabel="agent-steps", title="efficiency")
    if responsibility:
        gamma = np.asarray(traj.gamma)[np.asarray(traj.acted)]
        axes[1, 1].hist(gamma, bins=30, color="C4")
        axes[1, 1].set(xlabel="gamma", ylabel="agent-steps", title="gamma applied")
    else:
        axes[1, 1].hist(series["deviation"], bins=30, color="C4")
        axes[1, 1].set(xlabel="|u - u_des| (m/s^2)", ylabel="agent-steps", title="deviation from desired")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def animate_episode(path: Path, traj: Trajectory, episode_index: int, extent, dt: float, size_px: int = 320,
                    max_frames: int = 100) -> None:
    """GIF of one episode: discs coloured by the gamma applied at each step."""
    acted = np.asarray(traj.acted)[:, episode_index]
    gamma = np.asarray(traj.gamma)[:, episode_index]
    hi = float(max(1.0, np.nanmax(np.where(acted, gamma, 0.0))))
    renderer = SceneRenderer(extent, size_px, gamma_range=(0.0, hi))
    n_steps = acted.shape[0]
    stride = max(1, int(np.ceil(n_steps / max_frames)))
    frames = []
    for t in range(0, n_steps, stride):
        renderer.draw(np.asarray(traj.states)[t, episode_index], acted[t], np.asarray(traj.radii)[t, episode_index],
                      gamma[t], np.asarray(traj.route)[t, episode_index], title=f"t={t * dt:.1f}s")
        frames.append(renderer.rgb())
    write_gif(path, frames, dt * stride)


def simulate(scenario_name: str, policy_spec: str, episodes: int, seed: int, steps: int, out: str | Path,
             batch: int = 8, n_slots: int = 6, progress: bool = True, scenario_config: dict | None = None) -> dict:
    """Run, measure and plot; returns the metrics written to ``OUT/metrics.json``."""
    if episodes < 1 or steps < 1 or batch < 1:
        raise ValueError(f"--episodes, --steps and --batch must be >= 1, got {episodes}, {steps}, {batch}")
    scenario = make_scenario(scenario_name, **(scenario_config or {}))
    policy = load_policy(policy_spec, n_slots)
    direct = isinstance(policy, DirectControlPolicy)
    base = scenario.default_params()
    params = scenario.default_params(horizon=steps, action_mode=policy.action_mode, use_filter=not direct,
                                     filter=policy.filter_params or base.filter,
                                     desired=scenario_desired(policy.desired, base.desired))
    responsibility = policy.action_mode == "responsibility"
    start = time.perf_counter()
    traj = run_episodes(params, scenario, policy, episodes, seed, steps, batch, progress)
    elapsed = time.perf_counter() - start
    metrics = compute_metrics(traj, params.dt, responsibility)
    series = metrics.pop("_series")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "config": {"scenario": scenario_name, "scenario_config": _module_fields(scenario.config),
                   "policy": policy_spec, "policy_kind": type(policy).__name__, "action_mode": policy.action_mode,
                   "episodes": episodes, "seed": seed, "steps": steps, "batch": batch, "n_slots": n_slots,
                   "dt": params.dt, "use_filter": params.use_filter, "filter_beta1": params.filter.beta1,
                   "filter_beta2": params.filter.beta2, "filter": params.filter.to_dict(),
                   "desired_policy": params.desired.spec, "desired_gain": params.desired.gain,
                   "desired": params.desired.describe(), "gamma_sampler": _module_fields(params.gamma)},
        **metrics,
        "timing": {"seconds": elapsed, "agent_steps_per_s": float(np.asarray(traj.acted).sum() / max(elapsed, 1e-9))},
    }
    write_json(out / "metrics.json", result)
    plot_summary(out / "summary.png", traj, series, params.dt, responsibility,
                 f"{scenario_name}, policy {policy_spec}, {episodes} episodes x {steps} steps")
    animate_episode(out / "episode.gif", traj, 0, scenario.extent, params.dt)
    return result


def _module_fields(module) -> dict:
    fields = {}
    for field in dataclasses.fields(module):
        value = getattr(module, field.name)
        fields[field.name] = value if isinstance(value, (int, float, str, bool, tuple, type(None))) else repr(value)
    return fields


def format_metrics(result: dict) -> str:
    """A few lines for the terminal."""
    s, e, d, g = result["safety"], result["efficiency"], result["deviation"], result["gamma"]
    lines = [
        f"agents {s['agents']}, collided {s['agents_collided']} ({s['episodes_with_collision']} episodes), "
        f"min distance {s['min_distance_overall']}",
        f"exited {e['agents_exited']} ({e['exit_fraction']:.0%}), time to exit mean {e['time_to_exit_s']['mean']}, "
        f"mean speed {e['mean_speed']['mean']}",
        f"deviation |u - u_des| mean {d['norm']['mean']}, slack max {s['slack']['max']}",
    ]
    if g is not None:
        lines.append(f"gamma mean {g['mean']} (p5 {g['p5']}, p95 {g['p95']})")
    return "\n".join(lines)
