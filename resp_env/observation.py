"""Per-agent observations: own state plus the k nearest neighbours' relative states, with masks.

Layout of one agent's observation vector (``OBS_OWN + OBS_NEIGHBOUR * k`` floats, k = ``EnvParams.n_neighbours``):

    own (12):        [px, py, vx, vy, target_dx, target_dy, exit_dx, exit_dy, desired_speed, radius, gamma, active]
    neighbour j (6): [dpx, dpy, dvx, dvy, radius, mask]      for j = 1..k, nearest first

``target_d*`` / ``exit_d*`` are the current route waypoint and the exit relative to the agent; ``gamma`` is the
sampled gamma of the agent; ``active`` is 1 for a present agent (0 for an empty slot in the fixed-roster mode).
Neighbour entries are relative to the agent (``p_j - p_i``, ``v_j - v_i``); missing neighbours (fewer than k
other agents present) are all zeros with ``mask = 0``. Empty slots observe all zeros.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from resp_env.env_routes import target_point
from resp_env.env_types import EnvParams, EnvState

OBS_OWN = 12
OBS_NEIGHBOUR = 6
OWN_FEATURES = (
    "px", "py", "vx", "vy", "target_dx", "target_dy", "exit_dx", "exit_dy", "desired_speed", "radius", "gamma", "active",
)
NEIGHBOUR_FEATURES = ("dpx", "dpy", "dvx", "dvy", "radius", "mask")


def observation_size(params: EnvParams) -> int:
    return OBS_OWN + OBS_NEIGHBOUR * params.n_neighbours


def observe(state: EnvState, params: EnvParams) -> Float[Array, "N D"]:
    """Observations of every slot, ``(N, observation_size(params))`` float32 (layout in the module docstring)."""
    states = state.states
    present = state.present
    n = states.shape[0]
    pos = states[:, :2]
    target = target_point(state.route, state.target_index)
    exit_point = state.route[:, -1]
    own = jnp.concatenate(
        [
            states,
            target - pos,
            exit_point - pos,
            state.desired_speed[:, None],
            state.radii[:, None],
            state.gamma[:, None],
            jnp.ones((n, 1), states.dtype),
        ],
        axis=-1,
    )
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
        nb_radius = state.radii[idx][..., None]
        nb = jnp.concatenate([nb_rel, nb_radius, jnp.ones_like(nb_radius)], axis=-1)
        nb = jnp.where(found[..., None], nb, 0.0)
        parts.append(nb.reshape(n, k_avail * OBS_NEIGHBOUR))
    if k > k_avail:
        parts.append(jnp.zeros((n, (k - k_avail) * OBS_NEIGHBOUR), states.dtype))
    obs = jnp.concatenate(parts, axis=-1)
    return jnp.where(present[:, None], obs, 0.0).astype(jnp.float32)
