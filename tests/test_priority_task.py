"""The priority task (issue 36): the priority law and its observation columns, the priority-weighted reward, the
scripted rule, the registered ids, and the single-agent view whose episode is the env's."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.priority_rule import PriorityRuleAct, priority_rule
from resp_env.env import reset
from resp_env.env_types import EnvParams, RewardWeights
from resp_env.observation import NEIGHBOUR_FEATURES, OBS_NEIGHBOUR, OBS_OWN, OWN_FEATURES, observation_bounds
from resp_env.priority import NO_PRIORITY, PriorityLaw
from resp_env.rewards import V_MIN, compute_rewards
from scenarios import make_scenario

OWN_P = OWN_FEATURES.index("priority")
NB_P = NEIGHBOUR_FEATURES.index("priority")
NB_MASK = NEIGHBOUR_FEATURES.index("mask")
LAW = PriorityLaw(urgent_fraction=0.5, urgent_value=4.0)


def test_law_draws_its_two_classes_at_its_rate():
    draws = np.asarray(PriorityLaw().sample(jax.random.PRNGKey(0), 20_000))
    assert set(np.unique(draws).tolist()) == {1.0, 4.0}
    assert abs((draws == 4.0).mean() - 0.2) < 0.01
    assert PriorityLaw(urgent_value=0.5).bounds == (0.5, 1.0)
    with pytest.raises(ValueError, match="urgent_fraction"):
        PriorityLaw(urgent_fraction=1.5)


def test_priorities_are_drawn_at_reset_seen_in_own_and_neighbour_rows_and_change_no_other_draw():
    scenario = make_scenario("intersection", max_agents=6, n_initial=5)
    plain = scenario.default_params()
    with_law = dataclasses.replace(plain, priority=LAW)
    key = jax.random.PRNGKey(4)
    state0, obs0 = reset(key, plain, scenario)
    state, obs = reset(key, with_law, scenario)
    # The law draws from its own stream: the scene and the gammas are those of the env without it.
    np.testing.assert_array_equal(np.asarray(state.states), np.asarray(state0.states))
    np.testing.assert_array_equal(np.asarray(state.gamma), np.asarray(state0.gamma))
    np.testing.assert_array_equal(np.asarray(state0.priority), NO_PRIORITY)
    present = np.asarray(state.present)
    priority = np.asarray(state.priority)
    assert set(np.unique(priority[present]).tolist()) <= {1.0, 4.0} and (priority[present] == 4.0).any()
    obs = np.asarray(obs)
    np.testing.assert_array_equal(obs[present, OWN_P], priority[present])
    # Neighbour rows carry the neighbour's priority: match each one to the agent at that offset.
    pos = np.asarray(state.states[:, :2])
    for i in np.nonzero(present)[0]:
        rows = obs[i, OBS_OWN:].reshape(-1, OBS_NEIGHBOUR)
        for row in rows[rows[:, NB_MASK] > 0]:
            j = int(np.argmin(np.linalg.norm(pos - (pos[i] + row[:2]), axis=1)))
            assert row[NB_P] == priority[j]
    low, high = observation_bounds(with_law)
    assert low[OWN_P] == 0.0 and high[OWN_P] == 4.0 and high[OBS_OWN + NB_P] == 4.0
    assert observation_bounds(plain)[1][OWN_P] == 1.0
    # Without a law every agent observes priority 1: the layout is the same on every env.
    np.testing.assert_array_equal(np.asarray(obs0)[present, OWN_P], 1.0)


def test_priority_weighted_reward_is_the_team_sum_of_weighted_time_lost():
    rng = np.random.default_rng(0)
    n, dt = 5, 0.1
    velocity = rng.uniform(-1, 5, (n, 2)).astype(np.float32)
    heading = rng.uniform(-np.pi, np.pi, n).astype(np.float32)
    u_safe, u_des = rng.normal(size=(n, 2)).astype(np.float32), rng.normal(size=(n, 2)).astype(np.float32)
    collided = np.array([False, True, False, False, False])
    arrived = np.array([False, False, True, False, False])
    present = np.array([True, True, True, True, False])
    priority = np.array([4.0, 1.0, 1.0, 4.0, 4.0], np.float32)
    desired = np.array([4.0, 3.0, 0.1, 5.0, 4.0], np.float32)
    weights = RewardWeights(priority_weighted=True, deviation=0.2)
    got = np.asarray(compute_rewards(*map(jnp.asarray, (velocity, heading, u_safe, u_des, collided, arrived, present)),
                                     weights, dt, jnp.asarray(priority), jnp.asarray(desired)))
    along = np.sum(velocity * np.stack([np.cos(heading), np.sin(heading)], -1), -1)
    lost = (along / np.maximum(desired, V_MIN) - 1.0) * dt
    per_agent = (weights.progress * lost - weights.deviation * np.sum((u_safe - u_des) ** 2, -1) * dt
                 - weights.collision * collided + weights.arrival * arrived)
    team = np.sum(np.where(present, priority * per_agent, 0.0))
    np.testing.assert_allclose(got, np.where(present, team, 0.0), rtol=1e-5, atol=1e-5)
    # An agent at its desired speed straight ahead loses no time.
    at_speed = compute_rewards(jnp.asarray([[3.0, 0.0]]), jnp.zeros(1), jnp.zeros((1, 2)), jnp.zeros((1, 2)),
                               jnp.zeros(1, bool), jnp.zeros(1, bool), jnp.ones(1, bool),
                               RewardWeights(priority_weighted=True), dt, jnp.asarray([4.0]), jnp.asarray([3.0]))
    np.testing.assert_allclose(np.asarray(at_speed), 0.0, atol=1e-6)


def test_scripted_rule_follows_priority_relative_to_the_neighbours():
    params = EnvParams(priority=PriorityLaw(), n_neighbours=2)

    def row(own, neighbours):
        obs = np.zeros(OBS_OWN + OBS_NEIGHBOUR * 2, np.float32)
        obs[OWN_P] = own
        for k, p in enumerate(neighbours):
            obs[OBS_OWN + OBS_NEIGHBOUR * k + NB_P] = p
            obs[OBS_OWN + OBS_NEIGHBOUR * k + NB_MASK] = 1.0
        return obs

    rows = jnp.asarray(np.stack([row(4, [1, 1]), row(1, [4, 1]), row(1, [1]), row(4, []), row(4, [4])]))
    actions = np.asarray(priority_rule(rows, params, offset=0.1, slope=0.5))
    np.testing.assert_allclose(actions, [0.6, -0.4, 0.1, 0.1, 0.1], atol=1e-6)
    assert PriorityRuleAct(params)(rows[0]).shape == (1,)
    # Without a law every priority is 1: the rule is the constant offset.
    np.testing.assert_allclose(np.asarray(priority_rule(rows[2:3], EnvParams(n_neighbours=2))), 0.0, atol=1e-6)


def test_priority_ids_are_registered_with_the_task_settings():
    import gymnasium

    import wrappers  # noqa: F401  (registers the ids)
    from wrappers.envs import priority_intersection_v0
    from wrappers.registration import ID_DEFAULTS

    assert "resp/PriorityIntersection-v0" in gymnasium.registry
    assert ID_DEFAULTS["resp/PriorityIntersection-v0"]["others"] == "priority_rule"
    scenario, params = priority_intersection_v0.configure(max_cycles=50)
    assert params.priority == priority_intersection_v0.PRIORITY_LAW and params.rewards.priority_weighted
    assert params.filter.cbf.kind == "conflict_point" and params.filter.objective == "constraint_only"
    assert params.horizon == 50 and params.gamma_action_range == (0.01, 100.0)
    assert priority_intersection_v0.raw_env.metadata["name"] == "priority_intersection_v0"


# Slow marker (issue 33, session 12: the default suite ran 757 s cold, over its 12 minutes): a whole episode stepped
# from Python (about 30 s cold); assertions unchanged.
@pytest.mark.slow
def test_ego_acting_like_the_others_scores_the_teams_return_over_the_whole_episode():
    """With the ego's episode the env's (``whole_episode``, on with a priority-weighted reward) and the ego acting
    with the others' rule, the ego's return is the team's: the single-agent view cannot score differently from the
    team. Once the ego has left, its observation row is zeros and its reward is still the team's. The corridor (its
    step compiles in seconds) with the priority task's law and reward; the property does not depend on the scene.
    Two programs: the team's rollout and the single-agent step (``ego_returns`` is the same step under a scan;
    tests/test_ppo_jax.py runs it)."""
    from agents.priority_rule import PriorityRulePolicy
    from wrappers.ego import EgoCore
    from wrappers.ego_eval import seeded_keys, team_returns

    scenario = make_scenario("corridor", n_agents=4)
    horizon = 120
    params = scenario.default_params(horizon=horizon, priority=LAW, rewards=RewardWeights(priority_weighted=True))
    keys = seeded_keys([0, 1])
    team = team_returns(params, scenario, PriorityRulePolicy(), keys, horizon)
    core = EgoCore(scenario=scenario, params=params, population=PriorityRulePolicy())
    assert core.follows_episode and not EgoCore(scenario=scenario, params=scenario.default_params()).follows_episode
    act = PriorityRuleAct(params)
    step = jax.jit(core.step)
    gone_steps = 0
    for b, key in enumerate(keys):
        state, rows, _ = core.start(key, None, horizon)
        total, length, done = 0.0, 0, False
        while not done:
            here = bool(jnp.any(state.env.present & (state.env.agent_id == state.ego_id)))
            state, rows, _, done = step(state, act(rows["obs"][0]))
            total, length, done = total + float(rows["reward"][0]), length + 1, bool(done)
            if not here:
                gone_steps += 1
                assert not np.asarray(rows["obs"]).any()
        assert length == horizon  # the ego's episode ran to the time limit
        np.testing.assert_allclose(total, team[b], rtol=1e-4, atol=1e-4)
    assert gone_steps > 0, "an ego should leave the corridor before the time limit"
    assert (team != 0).all()
