"""The scripted responsibility rule of the priority task: an agent's gamma follows its priority relative to the
priorities of the neighbours it sees.

On the normalised action scale (``resp_env.spaces``: each unit of ``a`` is a fixed factor of the filter weight
``w = gamma + beta1``)::

    a_i = offset + slope * log(p_i / q_i) / log(Q)        clipped to [-1, 1]

with ``p_i`` the agent's priority, ``q_i`` the largest priority among the neighbours in its observation row (its
own when it sees none) and ``Q`` the largest priority the observation allows (``priority_bounds``). An urgent
agent among normal ones acts at ``offset + slope`` (its deviation is costly: the others yield), a normal agent
next to an urgent one at ``offset - slope`` (it yields), equals at ``offset``. It reads only the observation, so
the same rule acts on every face (the core's rollouts, the Gymnasium ego view, the gymnax face).

``PriorityRuleAct`` is the rule as an ``act(obs, key)`` function (``wrappers.ego_eval``, the gymnax face);
``PriorityRulePolicy`` as a policy of the core (every agent's gamma), the population of the priority id.

The defaults (``offset`` 0, ``slope`` 0.5) are for the priority task's action range (``a = 0`` is gamma 1, one
unit of ``a`` two decades of gamma): an urgent agent among normal ones acts at gamma 10, a normal agent next to an
urgent one at gamma 0.1 (``wrappers.envs.priority_intersection_v0``).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from resp_env.env_types import EnvParams, EnvState
from resp_env.observation import NEIGHBOUR_FEATURES, OBS_NEIGHBOUR, OBS_OWN, OWN_FEATURES, observe
from resp_env.priority import priority_bounds
from resp_env.spaces import gamma_of_action

OFFSET = 0.0
SLOPE = 0.5


def priority_rule(obs: Float[Array, "... D"], params: EnvParams, offset: float = OFFSET,
                  slope: float = SLOPE) -> Float[Array, "..."]:
    """Normalised actions ``(...)`` of the rule (module docstring) for observation rows ``obs (..., D)``."""
    own = obs[..., OWN_FEATURES.index("priority")]
    k = params.n_neighbours
    neighbours = obs[..., OBS_OWN:OBS_OWN + OBS_NEIGHBOUR * k].reshape(obs.shape[:-1] + (k, OBS_NEIGHBOUR))
    seen = neighbours[..., NEIGHBOUR_FEATURES.index("mask")] > 0.5
    theirs = jnp.max(jnp.where(seen, neighbours[..., NEIGHBOUR_FEATURES.index("priority")], 0.0), axis=-1)
    reference = jnp.where(jnp.any(seen, axis=-1), theirs, own)
    q_max = max(priority_bounds(params.priority)[1], 1.0 + 1e-6)  # a law of 1s: log(Q) = 0, every ratio is 1
    ratio = jnp.log(jnp.maximum(own, 1e-6) / jnp.maximum(reference, 1e-6)) / np.log(q_max)
    return jnp.clip(offset + slope * ratio, -1.0, 1.0)


class PriorityRuleAct(eqx.Module):
    """``act(obs (D,), key) -> action (1,)``: the rule on one observation row (normalised scale)."""

    params: EnvParams = eqx.field(static=True)
    offset: float = eqx.field(static=True, default=OFFSET)
    slope: float = eqx.field(static=True, default=SLOPE)

    def __call__(self, obs: Float[Array, "D"], key: jax.Array | None = None) -> Float[Array, "1"]:
        return priority_rule(obs, self.params, self.offset, self.slope)[None]


class PriorityRulePolicy(eqx.Module):
    """The rule as a memoryless responsibility policy of the core (``resp_env.rollout``): every agent's gamma."""

    offset: float = eqx.field(static=True, default=OFFSET)
    slope: float = eqx.field(static=True, default=SLOPE)
    action_mode: ClassVar[str] = "responsibility"
    filter_params: ClassVar[None] = None
    desired: ClassVar[None] = None

    def init(self, state: EnvState, params: EnvParams, recorded=None) -> tuple:
        return ()

    def __call__(self, key: jax.Array, state: EnvState, carry: tuple, params: EnvParams) -> tuple[Array, tuple]:
        action = priority_rule(observe(state, params), params, self.offset, self.slope)
        return gamma_of_action(action, params).astype(state.states.dtype), carry
