"""Closed-loop checks of the intersection (and the merge) by CBF kind: collisions, deadlocks and throughput of batched rollouts
(the ``conflict_point`` check of docs/filter.md; ``bench/intersection_throughput.py`` and
tests/test_conflict_point_env.py use it)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from resp_env.conflict_point import project, segments
from resp_env.env_types import GAMMA_RANGE, EnvParams
from resp_env.gamma_sampler import GammaSampler
from resp_env.rollout import rollout_jit
from scenarios.registry import make_scenario

LOW_GAMMA = 0.1
"""The low extreme of the deadlock check. Below it the objective itself stops agents (``u0 = gamma / (gamma +
beta1) u_des``: gamma 0 coasts, so an agent that has yielded to rest never restarts; the floor -0.09 drives
backwards at ``-9 u_des``), so "every agent leaves" is not the filter's to guarantee there."""
LEAVE_S = 35.0
"""Agents that entered at least this long before the end of the episode must have left it (free flow through
the intersection takes 12-20 s; an agent with gamma 0.1 that yields to everybody took over 25 s)."""
GRIDLOCK_S = 10.0
"""An agent still present at the end that moved slower than ``GRIDLOCK_SPEED`` for the last ``GRIDLOCK_S`` is
gridlocked."""
GRIDLOCK_SPEED = 0.2


OFF_ROUTE_M = (2.0, 5.0)
"""Distances from the route (m) whose exceedance ``intersection_closed_loop`` reports per agent (lane width is about
3.5 m: beyond 2 m an agent's centre is outside its lane)."""


def with_cbf_kind(scenario, kind: str, objective: str | None = None, **overrides) -> EnvParams:
    """The scenario's default params (its default filter) with only the CBF kind replaced (and the filter's
    objective, ``FilterParams.with_objective``, where ``objective`` is given)."""
    default = scenario.default_params().filter
    cbf = dataclasses.replace(default.cbf, kind=kind)
    filter_params = dataclasses.replace(default, cbf=cbf)
    if objective is not None:
        filter_params = filter_params.with_objective(objective)
        floor, ceiling = filter_params.gamma_range  # gammas the env accepts: within the filter's range
        overrides.setdefault("gamma_action_range", (max(GAMMA_RANGE[0], floor), min(GAMMA_RANGE[1], ceiling)))
    return scenario.default_params(filter=filter_params, **overrides)


@jax.jit
def _route_distance(states: jax.Array, route: jax.Array) -> jax.Array:
    """Distance of each agent ``states (T, B, N, 4)`` from its own route ``route (T, B, N, W, 2)``: ``(T, B, N)``,
    one time step at a time (``lax.map``) to bound the memory of the projection."""
    def one_step(args):
        s, r = args
        return project(s[..., :2], segments(r, jnp.ones(r.shape[:-1], bool)))[2]

    return jax.lax.map(one_step, (states, route))


def off_route_shares(traj, thresholds=OFF_ROUTE_M) -> dict[str, float]:
    """Share of the agents of ``traj`` (one per episode and agent id that acted) whose largest distance from its
    route while acting exceeded each threshold: ``{"off_route_2m_share": ..., "off_route_5m_share": ...}``."""
    distance = np.asarray(_route_distance(traj.states[:-1], traj.route[:-1]))
    acted, ids = np.asarray(traj.acted), np.asarray(traj.agent_id[:-1])
    t, b, n = np.nonzero(acted)
    agents, which = np.unique(np.stack([b, ids[t, b, n]], axis=1), axis=0, return_inverse=True)
    worst = np.zeros(len(agents))
    np.maximum.at(worst, which.reshape(-1), distance[t, b, n])
    return {f"off_route_{m:g}m_share": float(np.mean(worst > m)) if worst.size else 0.0 for m in thresholds}


def mixed_gamma_policy(key, obs, state, params):
    """Per agent (``state.gamma ~ U(0, 1)`` per episode): a third at the top of the action range (1e4), a third at
    ``LOW_GAMMA``, a third log-uniform between them."""
    g = state.gamma
    lo, hi = np.log(LOW_GAMMA), np.log(GAMMA_RANGE[1])
    between = jnp.exp(lo + (hi - lo) * (3.0 * g - 1.0))
    return jnp.where(g < 1 / 3, LOW_GAMMA, jnp.where(g > 2 / 3, GAMMA_RANGE[1], between))

def intersection_closed_loop(kind: str, n_envs: int, n_steps: int, policy=mixed_gamma_policy, seed: int = 7,
                             max_episode_agents: int | None = 10, scenario: str = "intersection",
                             objective: str | None = None, use_filter: bool = True, **config) -> dict:
    """``n_envs`` episodes of ``n_steps`` (one batched rollout) of the intersection (``intersection_v0``'s
    scenario and defaults; ``scenario="merge"``: the merge's; ``config`` overriding its config; arrivals capped at
    ``max_episode_agents``) on ``kind``, gammas from ``policy``. Returns colliding episodes, the min clearance (m),
    the agents that entered at least ``LEAVE_S`` before the end and neither left nor collided (deadlocked), the
    agents present at the end that stood still for the last ``GRIDLOCK_S`` (gridlocked), agents through per
    simulated minute, fallback steps, the max slack and the share of agents that left their route by more than
    ``OFF_ROUTE_M`` (``off_route_shares``). ``objective``: the filter's (default the scenario's); ``use_filter=False``:
    the same episodes without the filter (the reference for the off-route shares)."""
    scenario = make_scenario(scenario, **config)
    params = with_cbf_kind(scenario, kind, objective, horizon=n_steps, max_episode_agents=max_episode_agents,
                           gamma=GammaSampler(kind="uniform", low=0.0, high=1.0), use_filter=use_filter)
    _, traj = rollout_jit(jax.random.PRNGKey(seed), params, scenario, policy, n_envs, n_steps)
    collided = np.asarray(traj.collided)
    ids, acted, arrived = np.asarray(traj.agent_id[:-1]), np.asarray(traj.acted), np.asarray(traj.arrived)
    latest_entry = n_steps - int(round(LEAVE_S / params.dt))
    stuck = 0
    for b in range(n_envs):
        entered_early = set(ids[:latest_entry, b][acted[:latest_entry, b]].tolist())
        gone = set(ids[:, b][arrived[:, b] | collided[:, b]].tolist())
        stuck += len(entered_early - gone)
    tail = int(round(GRIDLOCK_S / params.dt))
    speed = np.linalg.norm(np.asarray(traj.states[-tail - 1:-1, ..., 2:]), axis=-1)  # (tail, B, N)
    present = np.asarray(traj.present[-tail - 1:-1])
    same = (ids[-tail:] == ids[-1:]).all(axis=0)  # the same agent held the slot all along
    gridlocked = present.all(axis=0) & same & (speed < GRIDLOCK_SPEED).all(axis=0)
    return {
        "colliding_episodes": int(collided.any(axis=(0, 2)).sum()),
        "min_clearance_m": float(np.asarray(traj.min_distance).min()),
        "deadlocked_agents": stuck,
        "gridlocked_agents": int(gridlocked.sum()),
        "agents_through_per_minute": float(arrived.sum() / n_envs / (n_steps * params.dt / 60.0)),
        "fallback_steps": int(np.asarray(traj.filter_fallback).sum()),
        "max_slack": float(np.asarray(traj.slack).max()),
        **off_route_shares(traj),
    }
