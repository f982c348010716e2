"""Versioned PettingZoo environments (PettingZoo naming): ``corridor_v0``, ``intersection_v0`` and
``priority_intersection_v0`` (the intersection as a priority task).

Each module has ``parallel_env(**kwargs)`` (the ``ParallelEnv``), ``env(**kwargs)`` (AEC: ``parallel_to_aec`` plus
PettingZoo's standard wrappers) and ``raw_env`` (the ``ParallelEnv`` class)::

    from wrappers.envs import corridor_v0
    env = corridor_v0.parallel_env(n_agents=6, render_mode="rgb_array")

The Gymnasium ids (``wrappers.registration``) are built on the same modules (``configure``).
"""

from wrappers.envs import corridor_v0, intersection_v0, priority_intersection_v0

__all__ = ["corridor_v0", "intersection_v0", "priority_intersection_v0"]
