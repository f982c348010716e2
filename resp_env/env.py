"""The functional multi-agent simulator: pure ``reset`` and ``step`` over ``EnvState`` (gymnax/jumanji style).

Every agent is a 2-D double integrator that acts through the joint responsibility filter. Both functions are
jit-able (``EnvParams`` and the scenario are static, hashable modules) and vmap-able over keys/states::

    state, obs = reset(key, params, scenario)
    state, obs, rewards, terminated, truncated, info = step(key, state, actions, params)

Action modes (``EnvParams.action_mode``):

- ``responsibility``: ``actions (N,)`` or ``(N, 1)`` is each agent's gamma; the desired policy
  (``EnvParams.desired``, a ``resp_env.desired.DesiredPolicy``) gives u_des and the filter projects it jointly.
- ``control``: ``actions (N, 2)`` is each agent's desired acceleration, projected by the filter with the sampled
  gamma (``EnvState.gamma``), or only clipped to ``|u_c| <= u_max`` when ``use_filter`` is off. Either way the
  applied control respects the speed limit ``EnvParams.speed_limit`` (``control_bounds``).

Done flags (per slot, ``(N,)``): ``terminated`` = the agent passed its exit or collided (with
``terminate_on_collision``); ``truncated`` = the time limit ``state.time_limit`` (``EnvParams.horizon`` unless a
host face set another) was reached while it was still active.
A terminated agent leaves; its slot is free for arrivals from the next step on. Arrivals (``EnvParams.arrivals``)
enter free slots and get fresh ids ``state.next_id, next_id + 1, ...``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable, Union

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from resp_env.cbf import pair_indices, start_conditions
from resp_env.desired import FREE_FLOW_MAX_YAW_RATE, DesiredContext
from resp_env.dynamics import step as integrate
from resp_env.env_routes import advance_waypoints, pursuit_yaw_rate, target_heading
from resp_env.env_types import EnvParams, EnvState, StepInfo
from resp_env.features import recent_acceleration, step_heading
from resp_env.filter import responsibility_filter
from resp_env.observation import observe
from resp_env.priority import draw_priorities
from resp_env.rewards import compute_rewards
from resp_env.types import Scene

NO_PAIR_DISTANCE = 1e6
# What an episode starts from, all the core needs of a scenario: a seeded generator ``key -> Scene`` or a given
# ``Scene``. The whole scenario contract (params, slots, arrivals, extent) is ``scenarios.base.Scenario``.
SceneSource = Union[Callable[[jax.Array], Scene], Scene]


def pad_scene(scene: Scene, n_slots: int) -> Scene:
    """Pad a scene with empty slots up to ``n_slots`` (raises ``ValueError`` if it has more slots than that)."""
    n = scene.states.shape[-2]
    if n > n_slots:
        raise ValueError(f"scene has {n} agent slots but EnvParams.max_agents is {n_slots}; raise max_agents")
    if n == n_slots:
        return scene
    extra = n_slots - n

    def pad(x, fill):
        widths = [(0, extra)] + [(0, 0)] * (x.ndim - 1)
        return jnp.pad(x, widths, constant_values=fill)

    return Scene(
        states=pad(scene.states, 0.0),
        present=pad(scene.present, False),
        radii=pad(scene.radii, 0.0),
        route=pad(scene.route, 0.0),
        desired_speed=pad(scene.desired_speed, 0.0),
        u_des=pad(scene.u_des, 0.0),
        agent_id=pad(scene.agent_id, -1),
    )


# Jitted (equinox's filter: arrays, a Scene's included, are traced; params and a scenario's settings are the cache
# key) so that an eager reset is one compiled program, not the hundred-odd op-by-op ones of the scene generator;
# inside a caller's jit or vmap the trace is inlined.
@eqx.filter_jit
def reset(key: jax.Array, params: EnvParams, scenario: SceneSource) -> tuple[EnvState, Float[Array, "N D"]]:
    """Start an episode: ``scenario(key)`` (or a given ``Scene``) padded to ``params.max_agents`` slots.

    Returns ``(state, obs (N, D))``. Empty slots get ``agent_id = -1``; ``next_id`` is one past the largest id.
    An unsafe start (agents in a pair that breaks the admission rule, ``start_unsafe``) is reported, not refused,
    in ``state.unsafe_start (N,)``: reset is traced, so it cannot raise on values; ``check_start`` refuses such a
    scene on the host. The filter's guarantees (docs/filter.md) cover only episodes without unsafe starts.
    """
    k_scene, k_gamma = jax.random.split(key)
    scene = scenario if isinstance(scenario, Scene) else scenario(k_scene)
    scene = pad_scene(scene, params.max_agents)
    present = jnp.asarray(scene.present, bool)
    states = jnp.asarray(scene.states)
    agent_id = jnp.where(present, jnp.asarray(scene.agent_id, jnp.int32), -1)
    state = EnvState(
        states=states,
        present=present,
        agent_id=agent_id,
        radii=jnp.asarray(scene.radii, states.dtype),
        route=jnp.asarray(scene.route, states.dtype),
        target_index=jnp.ones(params.max_agents, jnp.int32),
        desired_speed=jnp.asarray(scene.desired_speed, states.dtype),
        u_des=jnp.asarray(scene.u_des, states.dtype),
        gamma=params.gamma.sample(k_gamma, states, present, jnp.asarray(scene.route, states.dtype)),
        priority=draw_priorities(params.priority, key, params.max_agents, states.dtype),
        time=jnp.zeros((), jnp.int32),
        time_limit=jnp.asarray(params.horizon, jnp.int32),
        next_id=jnp.max(agent_id, initial=-1) + 1,
        key=key,
        unsafe_start=start_unsafe(states, jnp.asarray(scene.radii, states.dtype), present, params),
        history=jnp.zeros((params.desired.history_steps, params.max_agents, 6), states.dtype),
        history_mask=jnp.zeros((params.desired.history_steps, params.max_agents), bool),
    )
    state = push_history(state, present, present)
    return state, observe(state, params)


def push_history(state: EnvState, still: Bool[Array, "N"], entered: Bool[Array, "N"]) -> EnvState:
    """``state`` with its current states appended to ``EnvState.history`` (the oldest row dropped): rows of
    agents that ``entered`` their slot now are cleared first, and only ``still`` agents' new rows are marked
    observed. A no-op for ``T = 0``."""
    if state.history.shape[0] == 0:
        return state
    states = state.states
    towards = target_heading(states[:, :2], state.route, state.target_index)
    psi = step_heading(states[:, 2:], towards)
    row = jnp.concatenate([jnp.zeros_like(states[:, :1]), states, psi[:, None]], -1)
    kept = state.history_mask[1:] & ~entered[None]
    return dataclasses.replace(state, history=jnp.concatenate([state.history[1:], row[None]], 0),
                               history_mask=jnp.concatenate([kept, still[None]], 0))


def desired_controls(state: EnvState, params: EnvParams) -> Float[Array, "N 2"]:
    """u_des ``(N, 2)`` of ``params.desired``, heading along each agent's route (0 for empty slots): towards its
    target waypoint, or for a path-following policy the pure pursuit of the route (``lane_heading``). A policy with
    a road profile looks each agent's target speed up at its position (the env's frame is the world's). The yaw
    rate a policy may read (``free_flow``'s turn term, ``constant_turn_rate``) is the pure pursuit of the target
    waypoint (``resp_env.env_routes.pursuit_yaw_rate``): where recorded data hold the agent's own turning, the env
    has its route. A learned policy reads ``state.history`` and its recent acceleration from it, any other
    policy's recent acceleration is the scene's ``u_des``."""
    policy = params.desired
    speed = jnp.sqrt(jnp.sum(state.states[:, 2:] ** 2, -1) + 1e-12)
    towards = target_heading(state.states[:, :2], state.route, state.target_index)
    heading = policy.path_heading(state.states[:, :2], speed, state.route, None, towards)
    # The turn the route asks for, where recorded data give the agent's own yaw rate (pursuit_yaw_rate).
    turn = pursuit_yaw_rate(state.states, state.route, state.target_index, FREE_FLOW_MAX_YAW_RATE)
    recent = state.u_des
    if policy.history_steps:
        recent = recent_acceleration(state.history[..., 3:5], state.history_mask, policy.learned.recent_window, params.dt)
    ctx = DesiredContext(
        desired_speed=policy.road_speed(state.states[:, :2], heading, speed, turn, state.desired_speed),
        heading=heading,
        recent_accel=recent,
        yaw_rate=turn,
    )
    u = policy(state.states, ctx, state.history, state.history_mask)
    return jnp.where(state.present[:, None], u, 0.0)


def pairwise_clearance(
    states: Float[Array, "N 4"], radii: Float[Array, "N"], present: Bool[Array, "N"]
) -> tuple[Float[Array, ""], Bool[Array, "N"]]:
    """Smallest clearance ``|p_i - p_j| - r_i - r_j`` over present pairs, and which agents overlap another."""
    n = states.shape[0]
    if n < 2:
        return jnp.asarray(NO_PAIR_DISTANCE, states.dtype), jnp.zeros(n, bool)
    ii, jj = pair_indices(n)
    gap = jnp.linalg.norm(states[ii, :2] - states[jj, :2], axis=-1) - radii[ii] - radii[jj]
    both = present[ii] & present[jj]
    gap = jnp.where(both, gap, NO_PAIR_DISTANCE)
    hit = gap < 0.0
    collided = jnp.zeros(n, bool).at[ii].max(hit).at[jj].max(hit)
    return jnp.min(gap), collided


def control_bounds(states: Float[Array, "N 4"], params: EnvParams) -> tuple[Float[Array, "N 2"], Float[Array, "N 2"]]:
    """Per-agent box ``lower, upper (N, 2)`` of the step: ``|u_c| <= filter.u_max`` intersected with the speed
    limit ``|v_c + u_c dt| <= speed_limit`` (per component). ``lower <= upper`` always; an agent already above
    the limit must brake (its box is pinned at ``-+u_max`` on that component)."""
    u_max = params.filter.u_max
    upper = jnp.full(states[:, 2:].shape, u_max, states.dtype)
    if params.speed_limit is None:
        return -upper, upper
    v = states[:, 2:]
    upper = jnp.clip((params.speed_limit - v) / params.dt, -u_max, u_max)
    lower = jnp.clip((-params.speed_limit - v) / params.dt, -u_max, u_max)
    return lower, upper


def _within_speed_limit(states: Float[Array, "... 4"], params: EnvParams) -> Bool[Array, "..."]:
    if params.speed_limit is None:
        return jnp.ones(states.shape[:-1], bool)
    return jnp.all(jnp.abs(states[..., 2:]) <= params.speed_limit, axis=-1)


def start_unsafe(
    states: Float[Array, "N 4"], radii: Float[Array, "N"], present: Bool[Array, "N"], params: EnvParams
) -> Bool[Array, "N"]:
    """Agents that may not start where they are (the admission rule, ``resp_env.cbf.start_conditions``): present
    agents in a present pair that fails the start conditions of ``params.filter.cbf`` under ``filter.u_max``, or
    above the speed limit. With the filter off nothing is unsafe."""
    n = states.shape[0]
    if not params.use_filter:
        return jnp.zeros(n, bool)
    bad = present & ~_within_speed_limit(states, params)
    if n < 2:
        return bad
    ii, jj = pair_indices(n)
    ok = start_conditions(states[ii], states[jj], radii[ii] + radii[jj], params.filter.cbf, params.filter.u_max)
    fail = present[ii] & present[jj] & ~ok
    return bad.at[ii].max(fail).at[jj].max(fail)


def check_start(scene: Scene, params: EnvParams) -> None:
    """Refuse (``ValueError``) a scene whose start breaks the admission rule (``start_unsafe``), naming the
    agents. ``reset`` itself never raises (it is traced); it reports the same agents in ``EnvState.unsafe_start``."""
    scene = pad_scene(scene, params.max_agents)
    unsafe = np.asarray(start_unsafe(jnp.asarray(scene.states), jnp.asarray(scene.radii, jnp.asarray(scene.states).dtype),
                                     jnp.asarray(scene.present, bool), params))
    if unsafe.any():
        ids = np.asarray(scene.agent_id)[unsafe].tolist()
        raise ValueError(
            f"unsafe start: agents {ids} are in a pair that breaks the {params.filter.cbf.kind!r} CBF's start "
            f"conditions (overlap within the margin, barrier < 0, or cannot stop within its clearance at u_max = "
            f"{params.filter.u_max} m/s^2) or exceed the speed limit {params.speed_limit} m/s; move them apart or slow them"
        )


def _admissible(cand: Scene, wants: Bool[Array, "M"], state: EnvState, occupied: Bool[Array, "N"],
                params: EnvParams) -> Bool[Array, "M"]:
    """Candidates whose new pairs (with ``occupied`` agents and with earlier wanting candidates) may start."""
    if not params.use_filter:
        return jnp.ones(wants.shape, bool)
    cbf, u_max = params.filter.cbf, params.filter.u_max
    radius = cand.radii.astype(state.states.dtype)
    with_agents = start_conditions(cand.states[:, None], state.states[None], radius[:, None] + state.radii[None], cbf, u_max)
    ok = jnp.all(with_agents | ~occupied[None], axis=1)
    with_cands = start_conditions(cand.states[:, None], cand.states[None], radius[:, None] + radius[None], cbf, u_max)
    m = wants.shape[0]
    earlier = np.tril(np.ones((m, m), bool), k=-1)  # [k, j]: j < k
    ok = ok & jnp.all(with_cands | ~(wants[None] & earlier), axis=1)
    return ok & _within_speed_limit(cand.states, params)


def _admit_arrivals(
    key: jax.Array, state: EnvState, free: Bool[Array, "N"], occupied: Bool[Array, "N"], params: EnvParams
) -> tuple[EnvState, Bool[Array, "N"], Array]:
    """Place the arrival process's admissible candidates into ``free`` slots, in order; returns the state, the
    spawned mask and the number of candidates held back by the admission rule (``_admissible``)."""
    n = params.max_agents
    k_cand, k_gamma = jax.random.split(key)
    cand = params.arrivals(k_cand, state, params)
    wants = cand.present & (state.time < state.time_limit)
    admissible = _admissible(cand, wants, state, occupied, params)
    held = jnp.sum(wants & ~admissible).astype(jnp.int32)
    wants = wants & admissible
    if params.max_episode_agents is not None:
        wants = wants & (state.next_id + jnp.cumsum(wants) - 1 < params.max_episode_agents)
    cand_rank = jnp.cumsum(wants) - 1  # (M,)
    slot_rank = jnp.cumsum(free) - 1  # (N,)
    match = free[:, None] & wants[None, :] & (slot_rank[:, None] == cand_rank[None, :])  # (N, M)
    spawned = jnp.any(match, axis=1)
    pick = jnp.argmax(match, axis=1)  # candidate per slot (meaningful where spawned)
    new_ids = state.next_id + cand_rank[pick]

    def take(field, current):
        chosen = field[pick]
        mask = spawned.reshape((n,) + (1,) * (chosen.ndim - 1))
        return jnp.where(mask, chosen.astype(current.dtype), current)

    states = take(cand.states, state.states)
    route = take(cand.route, state.route)
    # An arrival draws its gamma from the scene it enters (state-dependent laws see its own entry state and route).
    fresh_gamma = params.gamma.sample(k_gamma, states, jnp.ones(n, bool), route)
    n_spawned = jnp.sum(spawned).astype(jnp.int32)
    state = EnvState(
        states=states,
        present=state.present | spawned,
        agent_id=jnp.where(spawned, new_ids.astype(jnp.int32), state.agent_id),
        radii=take(cand.radii, state.radii),
        route=route,
        target_index=jnp.where(spawned, 1, state.target_index),
        desired_speed=take(cand.desired_speed, state.desired_speed),
        u_des=take(cand.u_des, state.u_des),
        gamma=jnp.where(spawned, fresh_gamma, state.gamma),
        priority=jnp.where(spawned, draw_priorities(params.priority, k_gamma, n, states.dtype), state.priority),
        time=state.time,
        time_limit=state.time_limit,
        next_id=state.next_id + n_spawned,
        key=state.key,
        unsafe_start=state.unsafe_start & ~spawned,
        history=state.history,
        history_mask=state.history_mask,
    )
    return state, spawned, held


def _gamma_from_actions(actions: Array, n: int) -> Array:
    return jnp.reshape(actions, (n,))


# Jitted with ``params`` static (all its fields are static) for the same reason as ``reset``: an eager step is one
# program, not the op-by-op dispatch of every operation each step; inside a caller's jit or scan it is inlined.
# ``jax.jit``, not equinox's filter, so that actions given as Python numbers are traced, not a new cache entry each.
@functools.partial(jax.jit, static_argnames=("params",))
def step(
    key: jax.Array, state: EnvState, actions: Array, params: EnvParams
) -> tuple[EnvState, Float[Array, "N D"], Float[Array, "N"], Bool[Array, "N"], Bool[Array, "N"], StepInfo]:
    """Advance one step of ``params.dt``; returns ``(state, obs (N, D), rewards (N,), terminated (N,),
    truncated (N,), info: StepInfo)``.

    ``actions``: ``(N,)``/``(N, 1)`` gammas (``responsibility``) or ``(N, 2)`` accelerations (``control``); entries
    of empty slots are ignored. Outputs of a slot refer to the agent in ``info.agent_id`` (see ``StepInfo``).
    """
    n = params.max_agents
    k_gamma, k_arrivals = jax.random.split(key)
    present = state.present
    if params.gamma.resample == "step":
        state = dataclasses.replace(state, gamma=params.gamma.sample(k_gamma, state.states, present, state.route))
    heading = target_heading(state.states[:, :2], state.route, state.target_index)
    # Actions are clipped into their spaces: gammas into gamma_action_range, accelerations into |u_c| <= u_max;
    # the applied control also respects the speed limit (control_bounds), through the filter's box.
    lower, upper = control_bounds(state.states, params)
    if params.action_mode == "responsibility":
        gamma = jnp.clip(_gamma_from_actions(jnp.asarray(actions, state.states.dtype), n), *params.gamma_action_range)
        u_des = desired_controls(state, params)
    else:
        gamma = state.gamma
        u_des = jnp.where(present[:, None], jnp.reshape(jnp.asarray(actions, state.states.dtype), (n, 2)), 0.0)
        u_des = jnp.clip(u_des, -params.filter.u_max, params.filter.u_max)
    gamma = jnp.where(present, gamma, state.gamma)
    u_clipped = jnp.clip(u_des, lower, upper)
    no_flag = jnp.zeros((), bool)
    if params.use_filter:
        # The filter never returns an unconverged solve: it re-solves, then falls back (resp_env.filter).
        # The routes are the paths ahead of the conflict_point kind (ignored by the other kinds).
        result = responsibility_filter(u_des, state.states, gamma, present, state.radii, params.filter, lower, upper,
                                       paths=state.route)
        u_safe, slack = result.u, result.slack
        filter_ok = result.diagnostics.converged
        filter_resolved, filter_fallback = result.diagnostics.resolved, result.diagnostics.fallback
        pruned_violation = result.diagnostics.pruned_violation
    else:
        u_safe = u_clipped
        slack = jnp.zeros((), state.states.dtype)
        filter_ok = jnp.ones((), bool)
        filter_resolved = filter_fallback = pruned_violation = no_flag
    u_safe = jnp.where(present[:, None], u_safe, 0.0)

    moved = jnp.where(present[:, None], integrate(state.states, u_safe, params.dt), state.states)
    min_distance, collided = pairwise_clearance(moved, state.radii, present)
    target_index, exited = advance_waypoints(moved[:, :2], state.route, state.target_index, params.waypoint_lookahead)
    arrived = present & exited
    collided = present & collided
    rewards = compute_rewards(moved[:, 2:], heading, u_safe, u_des, collided, arrived, present, params.rewards, params.dt,
                              state.priority, state.desired_speed)

    done_agent = arrived | (collided & params.terminate_on_collision)
    terminated = present & done_agent
    time = state.time + 1
    truncated = present & ~terminated & (time >= state.time_limit)

    stepped = dataclasses.replace(state, states=moved, target_index=target_index, time=time, key=key)
    if params.arrivals is not None and params.arrivals.max_per_step > 0:
        combined, spawned, held = _admit_arrivals(k_arrivals, stepped, ~present, present & ~terminated, params)
    else:
        combined, spawned, held = stepped, jnp.zeros(n, bool), jnp.zeros((), jnp.int32)
    obs = observe(combined, params)
    still = (present & ~terminated) | spawned
    next_state = dataclasses.replace(combined, present=still, agent_id=jnp.where(still, combined.agent_id, -1),
                                     unsafe_start=combined.unsafe_start & still)
    next_state = push_history(next_state, still, spawned)
    no_more = (~jnp.any(still)) & (params.arrivals is None)
    info = StepInfo(
        u_des=u_des,
        u_safe=u_safe,
        gamma=gamma,
        slack=slack,
        filter_resolved=filter_resolved,
        filter_fallback=filter_fallback,
        min_distance=min_distance,
        collided=collided,
        arrived=arrived,
        acted=present,
        spawned=spawned,
        agent_id=jnp.where(present | spawned, combined.agent_id, -1),
        filter_ok=filter_ok,
        episode_done=(time >= state.time_limit) | no_more,
        arrivals_held=held,
        filter_pruned_violation=pruned_violation,
    )
    return next_state, obs, rewards, terminated, truncated, info


def scene_of(state: EnvState) -> Scene:
    """The ``Scene`` an ``EnvState`` corresponds to (to restart an episode from it with ``reset``)."""
    return Scene(
        states=state.states,
        present=state.present,
        radii=state.radii,
        route=state.route,
        desired_speed=state.desired_speed,
        u_des=state.u_des,
        agent_id=state.agent_id,
    )


__all__ = [
    "NO_PAIR_DISTANCE", "check_start", "control_bounds", "desired_controls", "pad_scene", "pairwise_clearance",
    "reset", "scene_of", "start_unsafe", "step",
]
