"""Closed-loop stress test of the filter through the env (slow): corridor with 2 and 6 agents and the
intersection, 200 episodes per setting (one batched rollout each), every agent acting with the same gamma from
{-0.09 (the floor), 0, 1e-3, 1, 10, 100, 300, 1e3, 1e4 (the range's top)}, and control mode at +-u_max (full
throttle along the desired control, and random +-u_max per component). No episode may collide, and no step may
need the safe fallback (the constraints can be met in all of these scenes).

Each scenario compiles one rollout per action mode (gamma is an array field of the policy, ``eqx.filter_jit``).
"""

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


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCENARIOS))
def test_no_collision_at_any_gamma_or_extreme_control(name):
    kind, config = SCENARIOS[name]
    scenario = make_scenario(kind, **config)
    failures = []
    params = scenario.default_params()
    for gamma in GAMMAS:
        collided, fallback, clearance = _outcome(scenario, params, SameGamma(jnp.asarray(gamma, jnp.float32)))
        if collided or fallback:
            failures.append(f"gamma {gamma}: {collided} collided episodes, {fallback} fallback steps, min {clearance:.3f}")
    params = scenario.default_params(action_mode="control")
    for random in (0, 1):
        collided, fallback, clearance = _outcome(scenario, params, ExtremeControl(jnp.asarray(random)))
        if collided or fallback:
            failures.append(f"control +-u_max (random={random}): {collided} collided, {fallback} fallback steps, "
                            f"min {clearance:.3f}")
    assert not failures, f"{name}: " + "; ".join(failures)
