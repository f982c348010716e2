"""Versioned PettingZoo environments (PettingZoo naming): every module here named ``<name>_v<version>``, e.g.
``corridor_v0``, ``intersection_v0``, ``priority_intersection_v0`` (the intersection as a priority task) and
``merge_v0``. A new module is found by its name (``wrappers.registration.versioned_modules``): it is imported
here and gets its Gymnasium id (``resp/<Name>-v<version>``) without another list to edit.

Each module has ``parallel_env(**kwargs)`` (the ``ParallelEnv``), ``env(**kwargs)`` (AEC: ``parallel_to_aec`` plus
PettingZoo's standard wrappers) and ``raw_env`` (the ``ParallelEnv`` class)::

    from wrappers.envs import corridor_v0
    env = corridor_v0.parallel_env(n_agents=6, render_mode="rgb_array")

The Gymnasium ids (``wrappers.registration``) are built on the same modules (``configure``).
"""

import importlib

from wrappers.registration import versioned_modules

__all__ = list(versioned_modules())
for _name in __all__:
    globals()[_name] = importlib.import_module(f"{__name__}.{_name}")
