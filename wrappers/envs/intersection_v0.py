"""``intersection_v0``: a 4-way unsignalised intersection with arrivals (``scenarios.intersection``).

``parallel_env(max_agents=8)``, ``env(...)`` (AEC), ``raw_env``; keywords in ``raw_env``'s docstring. This
version caps an episode at ``8 * max_agents`` agents (``EnvParams.max_episode_agents``), so the dynamic roster's
``possible_agents`` stays bounded; pass ``params=`` to change it.
"""

from wrappers.envs._versioned import versioned

EPISODE_AGENTS_PER_SLOT = 8

raw_env, parallel_env, env, configure = versioned(
    "intersection", 0, lambda scenario: {"max_episode_agents": EPISODE_AGENTS_PER_SLOT * scenario.max_agents}
)

__all__ = ["configure", "env", "parallel_env", "raw_env"]
