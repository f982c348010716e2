"""Policies: a stateful policy and its memoryless function roll out alike; learned policies load checkpoints and keep
history."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.checkpoint import save_model
from agents.mlp_cvae import MLPCVAE, MLPCVAEConfig
from agents.policies import (
    DirectControlPolicy,
    FixedGammaPolicy,
    GammaOverride,
    DesiredControlPolicy,
    ResponsibilityCVAEPolicy,
    env_policy,
    load_policy,
    push_history,
)
from agents.transformer_cvae import TransformerCVAE, TransformerCVAEConfig
from resp_env.env import reset
from resp_env.rollout import rollout
from scenarios.registry import make_scenario

TINY = dict(n_layers=1, n_heads=1, embed=8, hidden=8, latent=2, history_steps=3)


@pytest.fixture(scope="module")
def scenario():
    return make_scenario("intersection", max_agents=4, n_initial=3, arrival_rate=2.0)


@pytest.fixture(scope="module")
def initial_state(scenario):
    """One reset (jitted: faster than eager), shared by the policy tests."""
    params = scenario.default_params(use_filter=False)
    return jax.jit(reset, static_argnums=(1, 2))(jax.random.PRNGKey(0), params, scenario)[0]


def test_stateful_policy_matches_its_memoryless_function(scenario):
    # The core rollout threads a stateful policy's carry; the same policy as a plain function (no carry) must give
    # the same trajectory. The filter is off: this checks the loop, keys and arrivals, and keeps compilation short.
    params = scenario.default_params(horizon=12, use_filter=False, action_mode="control")
    policy = DesiredControlPolicy()
    run = jax.jit(rollout, static_argnums=(1, 2, 3, 4, 5))
    _, mine = run(jax.random.PRNGKey(3), params, scenario, policy, 2, 12)
    _, core = run(jax.random.PRNGKey(3), params, scenario, env_policy(policy), 2, 12)
    assert np.asarray(mine.acted).sum() > 0
    for a, b in zip(jax.tree_util.tree_leaves(mine), jax.tree_util.tree_leaves(core)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="acts in 'control' mode"):
        rollout(jax.random.PRNGKey(3), scenario.default_params(use_filter=False), scenario, policy, 1, 2)


def _three_steps(policy, state, params):
    """Call the policy on the same state three times (jitted once); returns the actions and the carries."""
    call = jax.jit(lambda k, s, c: policy(k, s, c, params))
    carry = policy.init(state, params)
    actions, carries = [], []
    for t in range(3):
        action, carry = call(jax.random.PRNGKey(t), state, carry)
        actions.append(np.asarray(action))
        carries.append(carry)
    return actions, carries


def test_learned_policy_loads_a_checkpoint_and_carries_history(scenario, initial_state, tmp_path):
    model = TransformerCVAE(TransformerCVAEConfig(activation="tanh", **TINY), jax.random.PRNGKey(0))
    stem = save_model(tmp_path / "transformer", model)
    policy = load_policy(str(stem))
    assert isinstance(policy, ResponsibilityCVAEPolicy) and policy.action_mode == "responsibility"
    params = scenario.default_params(use_filter=False)
    state = initial_state
    actions, carries = _three_steps(policy, state, params)
    present = np.asarray(state.present)
    floor = params.filter.gamma_floor
    for gamma in actions:
        assert gamma.shape == (4,) and np.isfinite(gamma).all()
        assert (gamma[present] > floor).all() and (gamma[present] < 1.0).all()
    assert not np.array_equal(actions[0], actions[1])  # gamma is drawn from the prior each step
    # The window fills one step per call (present agents only), oldest first.
    np.testing.assert_array_equal(np.asarray(carries[0].mask).sum(0), np.where(present, 1, 0))
    np.testing.assert_array_equal(np.asarray(carries[2].mask).sum(0), np.where(present, 3, 0))
    # A slot taken over by a new agent forgets the previous agent's past.
    reused = dataclasses.replace(state, agent_id=state.agent_id.at[0].set(99))
    window = push_history(carries[2], reused)
    assert np.asarray(window.mask)[:, 0].tolist() == [False, False, True]
    assert np.asarray(window.mask)[:, 1].all()


@pytest.mark.slow
def test_direct_and_mlp_checkpoints(scenario, initial_state, tmp_path):
    direct = TransformerCVAE(TransformerCVAEConfig(direct_u=True, **TINY), jax.random.PRNGKey(1))
    policy = load_policy(str(save_model(tmp_path / "direct", direct)))
    assert isinstance(policy, DirectControlPolicy) and policy.action_mode == "control"
    params = scenario.default_params(use_filter=False, action_mode="control")
    state = initial_state
    actions, _ = _three_steps(policy, state, params)
    assert actions[0].shape == (4, 2) and np.isfinite(actions[0]).all()
    assert (actions[0][~np.asarray(state.present)] == 0).all()

    mlp = MLPCVAE(MLPCVAEConfig(n_agents=4), jax.random.PRNGKey(2))
    policy = load_policy(str(save_model(tmp_path / "mlp", mlp)))
    assert isinstance(policy, ResponsibilityCVAEPolicy) and policy.n_slots == 4
    params = scenario.default_params(use_filter=False)
    actions, _ = _three_steps(policy, state, params)
    present = np.asarray(state.present)
    assert np.isfinite(actions[0]).all() and ((actions[0][present] > 0) & (actions[0][present] < 1)).all()  # softmax


def test_fixed_policy_and_override(scenario, initial_state):
    state, params = initial_state, scenario.default_params()
    gamma, carry = FixedGammaPolicy(0.3)(jax.random.PRNGKey(0), state, (), params)
    assert carry == () and np.allclose(np.asarray(gamma), 0.3)
    n = state.present.shape[0]
    mask = jnp.zeros(n, bool).at[0].set(True)
    over = GammaOverride(FixedGammaPolicy(0.3), mask, jnp.full(n, 5.0))
    gamma, _ = over(jax.random.PRNGKey(0), state, (), params)
    assert float(gamma[0]) == 5.0 and np.allclose(np.asarray(gamma[1:]), 0.3)
    with pytest.raises(ValueError, match="responsibility policy"):
        GammaOverride(DesiredControlPolicy(), mask, jnp.zeros(n))


def test_load_policy_errors(tmp_path):
    with pytest.raises(ValueError, match="needs a number"):
        load_policy("fixed:abc")
    with pytest.raises(FileNotFoundError):
        load_policy(str(tmp_path / "missing"))
    assert isinstance(load_policy("desired"), DesiredControlPolicy)
    assert load_policy("fixed:2.5").gamma == 2.5
