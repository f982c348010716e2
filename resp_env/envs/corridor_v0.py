"""``corridor_v0``: agents crossing a straight corridor from both ends (``scenarios.corridor``), no arrivals.

``parallel_env(n_agents=6)``, ``env(...)`` (AEC), ``raw_env``; keywords in ``raw_env``'s docstring.
"""

from resp_env.envs._versioned import versioned

raw_env, parallel_env, env = versioned("corridor", 0)

__all__ = ["env", "parallel_env", "raw_env"]
