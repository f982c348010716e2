"""Versioned PettingZoo environments (PettingZoo naming): ``corridor_v0`` and ``intersection_v0``.

Each module has ``parallel_env(**kwargs)`` (the ``ParallelEnv``), ``env(**kwargs)`` (AEC: ``parallel_to_aec`` plus
PettingZoo's standard wrappers) and ``raw_env`` (the ``ParallelEnv`` class)::

    from resp_env.envs import corridor_v0
    env = corridor_v0.parallel_env(n_agents=6, render_mode="rgb_array")

This subpackage is the one place where ``resp_env`` meets ``scenarios`` (it wires a registered scenario into the
wrapper); nothing else in ``resp_env`` imports it, so the core keeps its one-way dependencies.
"""

from resp_env.envs import corridor_v0, intersection_v0

__all__ = ["corridor_v0", "intersection_v0"]
