"""Closed-loop stress test of the filter through the env (slow): corridor with 2 and 6 agents and the
intersection, 200 episodes per setting (one batched rollout each), every agent acting with the same gamma from
{-0.09 (the floor), 0, 1e-3, 1, 10, 100, 300, 1e3, 1e4 (the range's top)}, and control mode at +-u_max (full
throttle along the desired control, and random +-u_max per component). No episode may collide, and no step may
need the safe fallback (the constraints can be met in all of these scenes).

Each scenario compiles one rollout per action mode (gamma is an array field of the policy, ``eqx.filter_jit``).
"""

from functools import lru_cache

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resp_env.env import desired_controls
from resp_env.env_types import GAMMA_RANGE
from resp_env.rollout import rollout_episodes
from scenarios import make_scenario

EPISODES = 200
GAMMAS = (GAMMA_RANGE[0], 0.0, 1e-3, 1.0, 10.0, 100.0, 300.0, 1e3, GAMMA_RANGE[1])
SCENARIOS = {"corridor_2": ("corridor", {"n_agents": 2}), "corridor_6": ("corridor", {"n_agents": 6}),
             "intersection": ("intersection", {})}


class SameGamma(eqx.Module):
    """Every agent acts with ``gamma`` (``responsibility`` mode)."""

    gamma: jax.Array
    action_mode: str = eqx.field(static=True, default="responsibility")

    def init(self, state, params, recorded=None):
        return ()

    def __call__(self, key, state, carry, params):
        return jnp.full(state.present.shape, self.gamma, state.states.dtype), carry


class ExtremeControl(eqx.Module):
    """``control`` mode at +-u_max: ``sign(u_des) u_max`` (``random = 0``) or random signs (``random = 1``)."""

    random: jax.Array
    action_mode: str = eqx.field(static=True, default="control")

    def init(self, state, params, recorded=None):
        return ()

    def __call__(self, key, state, carry, params):
        u_max = params.filter.u_max
        toward = jnp.sign(desired_controls(state, params))
        coin = jax.random.rademacher(key, toward.shape, state.states.dtype)
        return u_max * jnp.where(self.random > 0, coin, toward), carry


run = eqx.filter_jit(rollout_episodes)


def _outcome(scenario, params, policy):
    keys = jax.random.split(jax.random.PRNGKey(11), EPISODES)
    _, traj = run(keys, params, scenario, policy, params.horizon)
    collided = np.asarray(traj.collided).any(axis=(0, 2))
    return int(collided.sum()), int(np.asarray(traj.filter_fallback).sum()), float(np.asarray(traj.min_distance).min())


SETTINGS = [("gamma", g) for g in GAMMAS] + [("control", 0), ("control", 1)]

# The floor gamma at the intersection (every agent's unconstrained optimum -9 u_des) collided in 2 of 200 episodes
# until arrivals were admitted only into states the CBF can hold (docs/filter.md, "Admission") and the speed limit
# bounded the runaway speeds; it is now a plain case like the others.


def _cases():
    for name in SCENARIOS:
        for setting in SETTINGS:
            yield pytest.param(name, setting, id=f"{name}-{setting[0]}={setting[1]}")


@lru_cache(maxsize=None)
def _scenario_and_params(name, action_mode):
    kind, config = SCENARIOS[name]
    scenario = make_scenario(kind, **config)
    return scenario, scenario.default_params(action_mode=action_mode)


@pytest.mark.slow
@pytest.mark.parametrize(("name", "setting"), list(_cases()))
def test_no_collision_at_any_gamma_or_extreme_control(name, setting):
    kind, value = setting
    if kind == "gamma":
        scenario, params = _scenario_and_params(name, "responsibility")
        policy = SameGamma(jnp.asarray(value, jnp.float32))
    else:
        scenario, params = _scenario_and_params(name, "control")
        policy = ExtremeControl(jnp.asarray(value))
    collided, fallback, clearance = _outcome(scenario, params, policy)
    assert (collided, fallback) == (0, 0), (
        f"{name}, {kind} {value}: {collided} collided episodes, {fallback} fallback steps, min clearance {clearance:.3f}"
    )
