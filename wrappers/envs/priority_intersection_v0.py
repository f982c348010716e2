"""``priority_intersection_v0``: the intersection of ``intersection_v0`` as a priority task (issue 36).

Every agent draws a priority when it enters (``resp_env.priority.PriorityLaw``: 20% urgent at 4x, the rest 1x),
seen in its own observation row and its neighbours' rows; every present agent gets the team's priority-weighted
reward (``RewardWeights.priority_weighted``, formula in ``resp_env.rewards``: the priority-weighted time lost
against the desired speed, minus collisions, plus arrivals), so letting an urgent agent through first pays.

Choices, each measured with ``python bench/reward_incentive.py`` (docs/results.md, "The priority task"):

- The filter is the ``conflict_point`` kind, whose order rule lets the higher gamma pass a crossing first
  (``resp_env.conflict_point.order_key``), under the ``constraint_only`` objective: gamma then decides who yields
  and by how much, and does not also scale the desired control down (under the paper's objective a low gamma
  slows an agent everywhere, so yielding costs time even where nobody crosses its path).
- Actions span gamma 0.01-100 (``gamma_action_range``; normalised ``a = 0`` is gamma 1, each unit of ``a`` two
  decades: an order key ``2.5 s`` earlier, ``resp_env.conflict_point``).
- No deviation term (``RewardWeights.deviation = 0``): the time an agent loses to yielding is already the delay
  term, and the deviation's noise hid the rule's advantage under the paper objective.
- Episodes of 20 s (``horizon`` 200 steps); the single-agent view's episode is the env's
  (``wrappers.ego.EgoCore.whole_episode``), and its other agents follow the scripted priority rule
  (``agents.priority_rule``; ``wrappers.registration.ID_DEFAULTS``).

``parallel_env(max_agents=8)``, ``env(...)`` (AEC), ``raw_env``, ``configure``: keywords of ``intersection_v0``.
"""

import dataclasses

from resp_env.env_types import RewardWeights
from resp_env.priority import PriorityLaw
from wrappers.envs._versioned import versioned
from wrappers.envs.intersection_v0 import EPISODE_AGENTS_PER_SLOT

PRIORITY_LAW = PriorityLaw(urgent_fraction=0.2, urgent_value=4.0)
CBF_KIND = "conflict_point"
OBJECTIVE = "constraint_only"
GAMMA_ACTION_RANGE = (0.01, 100.0)
HORIZON = 200


def task_defaults(scenario) -> dict:
    """``EnvParams`` fields of the priority task on ``scenario`` (the intersection)."""
    base = scenario.default_params().filter
    return {
        "horizon": HORIZON,
        "max_episode_agents": EPISODE_AGENTS_PER_SLOT * scenario.max_agents,
        "filter": dataclasses.replace(base, cbf=dataclasses.replace(base.cbf, kind=CBF_KIND)).with_objective(OBJECTIVE),
        "gamma_action_range": GAMMA_ACTION_RANGE,
        "priority": PRIORITY_LAW,
        "rewards": RewardWeights(priority_weighted=True, deviation=0.0),
    }


raw_env, parallel_env, env, configure = versioned("intersection", 0, task_defaults, task="priority_intersection")

__all__ = ["configure", "env", "parallel_env", "raw_env"]
