"""``merge_v0``: a highway on-ramp joining a one-lane road, with arrivals on both (``scenarios.merge``).

``parallel_env(max_agents=8)``, ``env(...)`` (AEC), ``raw_env``; keywords in ``raw_env``'s docstring. As
``intersection_v0``, an episode is capped at ``8 * max_agents`` agents (``EnvParams.max_episode_agents``).
"""

from wrappers.envs._versioned import versioned
from wrappers.envs.intersection_v0 import EPISODE_AGENTS_PER_SLOT

raw_env, parallel_env, env, configure = versioned(
    "merge", 0, lambda scenario: {"max_episode_agents": EPISODE_AGENTS_PER_SLOT * scenario.max_agents}
)

__all__ = ["configure", "env", "parallel_env", "raw_env"]
