"""Per-agent observations: own state plus the k nearest neighbours' relative states, with masks.

Layout of one agent's observation vector (``OBS_OWN + OBS_NEIGHBOUR * k`` floats, k = ``EnvParams.n_neighbours``):

    own (13):        [px, py, vx, vy, target_dx, target_dy, exit_dx, exit_dy, desired_speed, radius, gamma, priority,
                      active]
    neighbour j (7): [dpx, dpy, dvx, dvy, radius, priority, mask]      for j = 1..k, nearest first

``target_d*`` / ``exit_d*`` are the current route waypoint and the exit relative to the agent; ``gamma`` is the
sampled gamma of the agent; ``priority`` its priority (value of time, ``resp_env.priority``; 1 for every agent
when the env has no priority law); ``active`` is 1 for a present agent (0 for an empty slot in the fixed-roster mode).
Neighbour entries are relative to the agent (``p_j - p_i``, ``v_j - v_i``); missing neighbours (fewer than k
other agents present) are all zeros with ``mask = 0``. Empty slots observe all zeros.

Frames (``EnvParams.observation_frame``): ``"world"`` keeps every vector in the world frame; ``"ego"`` rotates
the vectors (own velocity, target and exit offsets, neighbour offsets and relative velocities) into the agent's
frame, x along its heading to the current waypoint, y to its left; ``px, py`` stay world coordinates (where the
agent is on the map).

Bounds (``observation_bounds``): every feature is clipped to finite limits from ``EnvParams.observation_limits``
(P = position, V = speed, R = radius; G = ``gamma_bounds``):

    px, py in [-P, P]; vx, vy in [-V, V]; target_d*, exit_d* in [-2P, 2P]; desired_speed in [0, V];
    radius in [0, R]; gamma in G; priority in [0, Q] (Q = the law's largest priority, 1 without a law);
    active in [0, 1];
    dpx, dpy in [-2P, 2P]; dvx, dvy in [-2V, 2V]; neighbour radius in [0, R]; neighbour priority in [0, Q];
    mask in [0, 1].

The global ``state`` (``global_state``, PettingZoo's ``state()``) is every slot's own 13 features in the world
frame, ``(N * 13,)``, with the same bounds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from resp_env.env_routes import target_heading, target_point
from resp_env.env_types import EnvParams, EnvState
from resp_env.features import rotate
from resp_env.priority import priority_bounds

OWN_FEATURES = (
    "px", "py", "vx", "vy", "target_dx", "target_dy", "exit_dx", "exit_dy", "desired_speed", "radius", "gamma",
    "priority", "active",
)
NEIGHBOUR_FEATURES = ("dpx", "dpy", "dvx", "dvy", "radius", "priority", "mask")
OBS_OWN = len(OWN_FEATURES)
OBS_NEIGHBOUR = len(NEIGHBOUR_FEATURES)


def observation_size(params: EnvParams) -> int:
    return OBS_OWN + OBS_NEIGHBOUR * params.n_neighbours


def gamma_bounds(params: EnvParams) -> tuple[float, float]:
    """Interval holding every gamma the env can observe: the action range, the sampler's values, and [0, 1]
    (the corridor law's support)."""
    sampler = params.gamma
    values = (0.0, 1.0, *params.gamma_action_range, sampler.value)
    if sampler.kind == "uniform":
        values += (sampler.low, sampler.high)
    return float(min(values)), float(max(values))


def _own_bounds(params: EnvParams) -> tuple[np.ndarray, np.ndarray]:
    lim = params.observation_limits
    p, v, r = lim.position, lim.speed, lim.radius
    g_lo, g_hi = gamma_bounds(params)
    q_lo, q_hi = priority_bounds(params.priority)
    low = [-p, -p, -v, -v, -2 * p, -2 * p, -2 * p, -2 * p, 0.0, 0.0, g_lo, q_lo, 0.0]
    high = [p, p, v, v, 2 * p, 2 * p, 2 * p, 2 * p, v, r, g_hi, q_hi, 1.0]
    return np.asarray(low, np.float32), np.asarray(high, np.float32)


def observation_bounds(params: EnvParams) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)``, each ``(observation_size(params),)`` float32 (table in the module docstring)."""
    lim = params.observation_limits
    p, v, r = lim.position, lim.speed, lim.radius
    own_low, own_high = _own_bounds(params)
    q_lo, q_hi = priority_bounds(params.priority)
    nb_low = np.asarray([-2 * p, -2 * p, -2 * v, -2 * v, 0.0, q_lo, 0.0], np.float32)
    nb_high = np.asarray([2 * p, 2 * p, 2 * v, 2 * v, r, q_hi, 1.0], np.float32)
    k = params.n_neighbours
    return np.concatenate([own_low, np.tile(nb_low, k)]), np.concatenate([own_high, np.tile(nb_high, k)])


def state_bounds(params: EnvParams) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` of ``global_state``, each ``(N * OBS_OWN,)`` float32."""
    own_low, own_high = _own_bounds(params)
    return np.tile(own_low, params.max_agents), np.tile(own_high, params.max_agents)


def _own_features(state: EnvState, params: EnvParams, yaw: Array | None) -> Float[Array, "N 13"]:
    """Own features (module docstring) in the world frame (``yaw=None``) or rotated by ``-yaw (N,)``."""
    states = state.states
    n = states.shape[0]
    pos = states[:, :2]
    vectors = [states[:, 2:], target_point(state.route, state.target_index) - pos, state.route[:, -1] - pos]
    if yaw is not None:
        vectors = [rotate(x, -yaw) for x in vectors]
    return jnp.concatenate(
        [
            pos,
            *vectors,
            state.desired_speed[:, None],
            state.radii[:, None],
            state.gamma[:, None],
            state.priority[:, None],
            jnp.ones((n, 1), states.dtype),
        ],
        axis=-1,
    )


def global_state(state: EnvState, params: EnvParams) -> Float[Array, "S"]:
    """PettingZoo's global ``state()``: every slot's own features in the world frame, flattened ``(N * 13,)``
    float32, zeros for empty slots, clipped to ``state_bounds``."""
    own = jnp.where(state.present[:, None], _own_features(state, params, None), 0.0)
    low, high = _own_bounds(params)
    return jnp.clip(own, low, high).reshape(-1).astype(jnp.float32)


def observe(state: EnvState, params: EnvParams) -> Float[Array, "N D"]:
    """Observations of every slot, ``(N, observation_size(params))`` float32 (layout in the module docstring)."""
    states = state.states
    present = state.present
    n = states.shape[0]
    yaw = target_heading(states[:, :2], state.route, state.target_index) if params.observation_frame == "ego" else None
    own = _own_features(state, params, yaw)
    k = params.n_neighbours
    k_avail = min(k, n - 1)
    parts = [own]
    if k_avail > 0:
        rel = states[None, :, :] - states[:, None, :]  # (N, N, 4): row i holds x_j - x_i
        dist_sq = jnp.sum(rel[..., :2] ** 2, axis=-1)
        valid = present[None, :] & present[:, None] & ~jnp.eye(n, dtype=bool)
        score = jnp.where(valid, -dist_sq, -jnp.inf)
        top, idx = jax.lax.top_k(score, k_avail)  # nearest first
        found = jnp.isfinite(top)
        nb_rel = jnp.take_along_axis(rel, idx[..., None], axis=1)
        if yaw is not None:
            nb_rel = jnp.concatenate([rotate(nb_rel[..., :2], -yaw[:, None]), rotate(nb_rel[..., 2:], -yaw[:, None])], -1)
        nb_radius = state.radii[idx][..., None]
        nb_priority = state.priority[idx][..., None]
        nb = jnp.concatenate([nb_rel, nb_radius, nb_priority, jnp.ones_like(nb_radius)], axis=-1)
        nb = jnp.where(found[..., None], nb, 0.0)
        parts.append(nb.reshape(n, k_avail * OBS_NEIGHBOUR))
    if k > k_avail:
        parts.append(jnp.zeros((n, (k - k_avail) * OBS_NEIGHBOUR), states.dtype))
    low, high = observation_bounds(params)
    obs = jnp.clip(jnp.concatenate(parts, axis=-1), low, high)
    return jnp.where(present[:, None], obs, 0.0).astype(jnp.float32)
