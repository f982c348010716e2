"""The one definition of the env's action and observation spaces and of the action scale (every face uses it).

Action scales (``ACTION_SCALES``):

- ``"normalised"`` (default of the PettingZoo, Gymnasium and vector envs): ``Box(-1, 1)``. In ``responsibility``
  mode ``a`` maps to the agent's filter weight ``w = gamma + beta1`` on a log scale over the supported range::

      log w = log w_lo + (a + 1) / 2 * (log w_hi - log w_lo),   gamma = w - beta1,

  with ``[w_lo, w_hi] = EnvParams.gamma_action_range + beta1`` (defaults ``[0.01, 1e4 + 0.1]``: ``a = -1`` is the
  most responsible agent the filter supports, ``gamma = -0.09``; ``a = 1`` is ``gamma = 1e4``; ``a = 0`` is
  ``w ~= 10``). The filter's cost of agent i's deviation is ``w_i / max_j w_j``, so only differences of ``a``
  between agents matter, and a Gaussian policy head or ``action_space.sample()`` spreads over every ratio the
  filter can express. In ``control`` mode ``a`` is the acceleration in units of ``filter.u_max``.
- ``"gamma"``: the raw action, ``Box(gamma_lo, gamma_hi)`` of gammas (or ``Box(-u_max, u_max)`` of
  accelerations).

Actions outside the box are clipped into it (the core clips gammas into ``gamma_action_range`` again).
"""

from __future__ import annotations

import math

import gymnasium
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from resp_env.env_types import EnvParams
from resp_env.observation import observation_bounds, state_bounds

ACTION_SCALES = ("normalised", "gamma")


def check_action_scale(scale: str) -> str:
    if scale not in ACTION_SCALES:
        raise ValueError(f"unknown action_scale {scale!r}; choose one of {', '.join(ACTION_SCALES)}")
    return scale


def action_size(params: EnvParams) -> int:
    """Per-agent action width: 1 (gamma) in ``responsibility`` mode, 2 (acceleration) in ``control`` mode."""
    return 1 if params.action_mode == "responsibility" else 2


def _log_weights(params: EnvParams) -> tuple[float, float]:
    lo, hi = params.gamma_action_range
    beta1 = params.filter.beta1
    return math.log(lo + beta1), math.log(hi + beta1)


def gamma_of_action(action: Array, params: EnvParams) -> Array:
    """Normalised ``action in [-1, 1]`` (any shape) -> gamma (module docstring); clipped into the box first."""
    log_lo, log_hi = _log_weights(params)
    a = jnp.clip(action, -1.0, 1.0)
    weight = jnp.exp(log_lo + 0.5 * (a + 1.0) * (log_hi - log_lo))
    return (weight - params.filter.beta1).astype(jnp.result_type(action, jnp.float32))


def action_of_gamma(gamma: Array, params: EnvParams) -> Array:
    """The inverse of ``gamma_of_action``: gamma (clipped into ``gamma_action_range``) -> normalised action."""
    log_lo, log_hi = _log_weights(params)
    lo, hi = params.gamma_action_range
    weight = jnp.clip(gamma, lo, hi) + params.filter.beta1
    return (2.0 * (jnp.log(weight) - log_lo) / (log_hi - log_lo) - 1.0).astype(jnp.result_type(gamma, jnp.float32))


def env_actions(actions: Array, params: EnvParams, scale: str) -> Array:
    """Actions of ``scale`` -> the core's actions (gammas, or accelerations in m/s^2); same shape."""
    if scale == "gamma":
        return actions
    if params.action_mode == "responsibility":
        return gamma_of_action(actions, params)
    return jnp.clip(actions, -1.0, 1.0) * params.filter.u_max


def scaled_actions(env_actions_: Array, params: EnvParams, scale: str) -> Array:
    """The core's actions -> actions of ``scale`` (the inverse of ``env_actions`` inside the box)."""
    if scale == "gamma":
        return env_actions_
    if params.action_mode == "responsibility":
        return action_of_gamma(env_actions_, params)
    return env_actions_ / params.filter.u_max


class BoundedBox(gymnasium.spaces.Box):
    """A ``Box`` whose ``sample()`` takes the short path for a fully bounded float box: the same draw from the
    same generator as ``Box.sample`` (``np_random.uniform(low, high)``), without its per-interval bookkeeping,
    whose cost per call rivalled the compiled step (docs/measured.md)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._short_path = self.dtype.kind == "f" and self.is_bounded("both")

    def sample(self, mask=None, probability=None):
        if mask is None and probability is None and self._short_path:
            return self.np_random.uniform(low=self.low, high=self.high, size=self.shape).astype(self.dtype)
        return super().sample(mask, probability)


def action_space(params: EnvParams, scale: str = "normalised", lead: tuple[int, ...] = ()) -> BoundedBox:
    """Action space of ``lead`` agents (``()``: one agent, shape ``(action_size,)``; ``(N,)``: ``(N, 1)`` gammas
    are given as ``(N,)``, accelerations as ``(N, 2)``)."""
    check_action_scale(scale)
    width = action_size(params)
    shape = (*lead, width) if (not lead or width > 1) else lead
    if scale == "normalised":
        return BoundedBox(-1.0, 1.0, shape, np.float32)
    if params.action_mode == "responsibility":
        lo, hi = params.gamma_action_range
        return BoundedBox(lo, hi, shape, np.float32)
    u = params.filter.u_max
    return BoundedBox(-u, u, shape, np.float32)


def observation_space(params: EnvParams, lead: tuple[int, ...] = ()) -> BoundedBox:
    """Observation space of ``lead`` agents: ``Box (*lead, D)`` float32 with ``resp_env.observation``'s bounds."""
    low, high = observation_bounds(params)
    return BoundedBox(np.broadcast_to(low, (*lead, low.size)).copy(), np.broadcast_to(high, (*lead, high.size)).copy(),
                      dtype=np.float32)


def global_state_space(params: EnvParams) -> BoundedBox:
    """PettingZoo's ``state_space``: ``(N * 13,)`` float32 (``resp_env.observation.global_state``)."""
    return BoundedBox(*state_bounds(params), dtype=np.float32)


def batched(space: gymnasium.spaces.Box, n_envs: int) -> BoundedBox:
    """``space`` with a leading axis of ``n_envs``."""
    return BoundedBox(np.broadcast_to(space.low, (n_envs, *space.shape)).copy(),
                      np.broadcast_to(space.high, (n_envs, *space.shape)).copy(), dtype=space.dtype)
