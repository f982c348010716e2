"""Counterfactual responsibility: replay a recorded scene with some agents' gamma altered, and compare.

Scenes come from ``training.replay_scene`` (``CACHE:INDEX`` or a scene file); figures from
``training.plots_counterfactual``.

Factual and counterfactual: both start from ``reset`` of the same scene with the same key and run the same
policy (a checkpoint: gamma drawn from its prior every step for all agents jointly, from the scene seen by its
first slot, the recorded ego, as the model was trained; or ``fixed:VALUE``). The *factual* replay is the
simulator's replay with the policy's own gamma for everyone, not the recording; the *counterfactual* replaces the
gamma of the chosen agents: ``selfish`` (a high gamma, default ``SELFISH_GAMMA``: deviating is costly, others must
make way), ``yielding`` (the convexity floor ``-beta1 + gamma_margin``: it takes the whole burden) or
``posterior`` (a draw from the learned posterior q(z | s, u) given the recorded controls at T, held for the
replay). ``--gamma`` sets the value for ``selfish``/``yielding``. Both worlds run in one vmapped, jitted call, so
an unaltered counterfactual reproduces the factual replay exactly. Agents stay after a collision
(``terminate_on_collision=False``) so that every agent is compared over the whole replay.

Per agent: ``min_distance`` (smallest clearance to any other agent, m), ``collision``, ``distance_travelled``
(m), ``delay_s`` (distance behind the factual replay at the end, divided by the factual mean speed: the time it
would need to catch up), ``control_effort`` (``sum |u|^2 dt``), ``deviation`` (``sum |u - u_des|^2 dt``) and the
mean gamma.
"""

from __future__ import annotations

import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from agents.policies import GammaOverride, ResponsibilityCVAEPolicy
from resp_env.env import reset
from resp_env.env_types import EnvParams
from resp_env.gamma_sampler import GammaSampler
from resp_env.rollout import Trajectory, episode
from training.plots_counterfactual import animate_side_by_side, plot_side_by_side
from training.progress import phase
from training.replay_scene import ReplayScene, load_replay_scene
from training.run_folder import write_json

MODES = ("selfish", "yielding", "posterior")
SELFISH_GAMMA = 10.0


# -- running -----------------------------------------------------------------------------------------------------
def replay_params(replay: ReplayScene, policy, n_steps: int) -> EnvParams:
    """Env settings of a replay: the scene's dt and gain, no arrivals, agents stay after collisions, the
    the policy's filter whole (``policy.filter_params``: the checkpoint's), else the env's default filter."""
    return EnvParams(
        dt=replay.dt, horizon=n_steps, max_agents=replay.n_slots, filter=policy.filter_params or EnvParams().filter,
        action_mode="responsibility", desired_policy="linear_feedback", desired_gain=replay.desired_gain,
        gamma=GammaSampler(kind="fixed", value=1.0), terminate_on_collision=False, arrivals=None,
    )


@eqx.filter_jit
def _run_worlds(key, scene, recorded, policy, masks, values, params, n_steps):
    """Episodes of ``GammaOverride(policy, masks[w], values[w])`` for each world w, same key: ``(W, T, ...)``."""
    def world(mask, value):
        return episode(key, params, scene, GammaOverride(policy, mask, value), n_steps, recorded)[1]

    return jax.vmap(world)(masks, values)


def _to_jax(tree):
    return jax.tree_util.tree_map(jnp.asarray, tree)


def counterfactual_gamma(replay: ReplayScene, policy, params: EnvParams, mode: str, gamma: float | None,
                         key: jax.Array) -> np.ndarray:
    """The gamma ``(N,)`` the altered agents get in ``mode`` (every slot's value; the mask picks the agents)."""
    n = replay.n_slots
    if mode == "selfish":
        return np.full(n, SELFISH_GAMMA if gamma is None else gamma, np.float32)
    if mode == "yielding":
        value = params.filter.gamma_floor if gamma is None else gamma
        if value < params.filter.gamma_floor:
            raise ValueError(f"gamma {value} is below the convexity floor {params.filter.gamma_floor}")
        return np.full(n, value, np.float32)
    if mode != "posterior":
        raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    if not isinstance(policy, ResponsibilityCVAEPolicy):
        raise ValueError("--mode posterior needs a learned responsibility checkpoint as --policy")
    if replay.control is None:
        raise ValueError(f"{replay.source}: the scene has no observed control, which --mode posterior needs")
    if gamma is not None:
        raise ValueError("--gamma has no meaning with --mode posterior (gamma comes from the posterior)")
    state, _ = reset(key, params, _to_jax(replay.scene))
    carry = policy.init(state, params, None if replay.history is None else _to_jax(replay.history))
    return np.asarray(policy.posterior_gamma(jax.random.fold_in(key, 7), state, carry, params,
                                             jnp.asarray(replay.control)))


def run_counterfactual(replay: ReplayScene, policy, altered: np.ndarray, values: np.ndarray, n_steps: int,
                       key: jax.Array, params: EnvParams | None = None) -> tuple[Trajectory, Trajectory]:
    """Factual and counterfactual replays ``(T, N, ...)`` each: ``altered (N,)`` slots get ``values (N,)``."""
    params = replay_params(replay, policy, n_steps) if params is None else params
    n = replay.n_slots
    masks = jnp.asarray(np.stack([np.zeros(n, bool), np.asarray(altered, bool)]))
    gammas = jnp.asarray(np.stack([np.zeros(n, np.float32), np.asarray(values, np.float32)]))
    recorded = None if replay.history is None else _to_jax(replay.history)
    worlds = _run_worlds(key, _to_jax(replay.scene), recorded, policy, masks, gammas, params, n_steps)
    worlds = jax.tree_util.tree_map(np.asarray, worlds)
    factual = jax.tree_util.tree_map(lambda x: x[0], worlds)
    counterfactual = jax.tree_util.tree_map(lambda x: x[1], worlds)
    return factual, counterfactual


# -- comparison --------------------------------------------------------------------------------------------------
def agent_outcomes(traj: Trajectory, dt: float) -> dict[str, np.ndarray]:
    """Per-slot outcomes ``(N,)`` of one replay with a fixed roster (module docstring)."""
    acted = np.asarray(traj.acted)
    pos = np.asarray(traj.final_states)[..., :2]  # (T, N, 2) after each step
    radii = np.asarray(traj.radii)[0]
    gap = np.linalg.norm(pos[:, :, None] - pos[:, None, :], axis=-1) - radii[None, :, None] - radii[None, None, :]
    both = acted[:, :, None] & acted[:, None, :] & ~np.eye(acted.shape[1], dtype=bool)[None]
    gap = np.where(both, gap, np.inf)
    min_distance = gap.min(axis=(0, 2))
    start = np.asarray(traj.states)[0, :, :2]
    path = np.concatenate([start[None], pos], axis=0)
    travelled = (np.linalg.norm(np.diff(path, axis=0), axis=-1) * acted).sum(0)
    u, u_des = np.asarray(traj.u_safe), np.asarray(traj.u_des)
    effort = ((u**2).sum(-1) * acted).sum(0) * dt
    deviation = (((u - u_des) ** 2).sum(-1) * acted).sum(0) * dt
    gamma = np.where(acted, np.asarray(traj.gamma), np.nan)
    return {
        "min_distance": min_distance, "collision": (gap < 0).any(axis=(0, 2)), "distance_travelled": travelled,
        "control_effort": effort, "deviation": deviation,
        "gamma_mean": np.nanmean(np.where(acted.any(0), gamma, 0.0), axis=0),
    }


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def compare(replay: ReplayScene, factual: Trajectory, counterfactual: Trajectory, altered: np.ndarray) -> dict:
    """JSON-able comparison: per agent (by label) and for the scene."""
    dt = replay.dt
    f, c = agent_outcomes(factual, dt), agent_outcomes(counterfactual, dt)
    duration = factual.u_safe.shape[0] * dt
    agents = {}
    present = np.asarray(replay.scene.present, bool)
    for i in np.flatnonzero(present):
        mean_speed = f["distance_travelled"][i] / duration
        delay = (f["distance_travelled"][i] - c["distance_travelled"][i]) / max(mean_speed, 0.1)

        def outcome(o):
            return {"min_distance": _finite(o["min_distance"][i]), "collision": bool(o["collision"][i]),
                    "distance_travelled": float(o["distance_travelled"][i]), "control_effort": float(o["control_effort"][i]),
                    "deviation": float(o["deviation"][i]), "gamma_mean": float(o["gamma_mean"][i])}

        agents[replay.labels[i]] = {"slot": int(i), "altered": bool(altered[i]), "factual": outcome(f),
                                    "counterfactual": outcome(c), "delay_s": float(delay)}

    def scene_outcome(traj, o):
        return {"min_distance": _finite(np.min(o["min_distance"][present], initial=np.inf)),
                "collision": bool(o["collision"][present].any()),
                "slack_max": float(np.max(traj.slack)), "slack_sum": float(np.sum(traj.slack))}

    return {"agents": agents, "scene": {"factual": scene_outcome(factual, f), "counterfactual": scene_outcome(counterfactual, c)}}


# -- the command -------------------------------------------------------------------------------------------------
def altered_mask(replay: ReplayScene, agents: list[str]) -> np.ndarray:
    """Slots of the named agents; unknown names raise ``ValueError`` listing the scene's agents."""
    known = [label for label in replay.labels if label]
    mask = np.zeros(replay.n_slots, bool)
    for name in agents:
        if name not in known:
            raise ValueError(f"agent {name!r} is not in scene {replay.source}; its agents are {', '.join(known)}")
        mask[replay.labels.index(name)] = True
    return mask


def counterfactual_command(scene: str, agents: list[str], gamma: float | None, mode: str, policy_spec: str,
                           n_steps: int, seed: int, out: str | Path, n_slots: int = 6, time_warm: bool = False) -> dict:
    """Everything ``resp counterfactual`` does; returns the summary written to ``OUT/summary.json``."""
    from agents.policies import load_policy

    if n_steps < 1:
        raise ValueError(f"--steps must be >= 1, got {n_steps}")
    with phase("load scene and policy"):
        replay = load_replay_scene(scene)
        policy = load_policy(policy_spec, n_slots, joint=True)
    if policy.action_mode != "responsibility":
        raise ValueError(f"--policy {policy_spec} chooses controls, not gamma: a counterfactual needs a responsibility "
                         "policy (a responsibility checkpoint or fixed:VALUE)")
    altered = altered_mask(replay, agents)
    params = replay_params(replay, policy, n_steps)
    key = jax.random.PRNGKey(seed)
    with phase(f"gamma of the {mode} agents"):
        values = counterfactual_gamma(replay, policy, params, mode, gamma, key)
    start = time.perf_counter()
    with phase("compile and run both replays"):
        factual, cf = run_counterfactual(replay, policy, altered, values, n_steps, key, params)
    timing = {"first_call_s": time.perf_counter() - start}
    if time_warm:
        start = time.perf_counter()
        run_counterfactual(replay, policy, altered, values, n_steps, key, params)
        timing["warm_call_s"] = time.perf_counter() - start
    out = Path(out)
    summary = {
        "config": {"scene": scene, "agents": agents, "mode": mode, "gamma": gamma, "policy": policy_spec,
                   "steps": n_steps, "seed": seed, "n_slots": n_slots, "dt": replay.dt,
                   "counterfactual_gamma": {replay.labels[i]: float(values[i]) for i in np.flatnonzero(altered)},
                   "factual": "the simulator's replay of the scene with the policy's own gamma for every agent"},
        **compare(replay, factual, cf, altered),
        "timing": timing,
    }
    names = ", ".join(agents)
    with phase("plot comparison.png and counterfactual.gif"):
        plot_side_by_side(out / "comparison.png", replay, factual, cf, altered,
                          f"{replay.source}: {names} {mode} (gamma {', '.join(f'{values[i]:.2f}' for i in np.flatnonzero(altered))})")
        animate_side_by_side(out / "counterfactual.gif", replay, factual, cf)
    write_json(out / "summary.json", summary)
    return summary
