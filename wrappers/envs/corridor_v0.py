"""``corridor_v0``: agents crossing a straight corridor from both ends (``scenarios.corridor``), no arrivals.

``parallel_env(n_agents=6)``, ``env(...)`` (AEC), ``raw_env``; keywords in ``raw_env``'s docstring.
"""

from wrappers.envs._versioned import versioned

raw_env, parallel_env, env, configure = versioned("corridor", 0)

__all__ = ["configure", "env", "parallel_env", "raw_env"]
