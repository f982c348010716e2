"""wrappers: the host adapters of resp over the functional core (``resp_env``), in waymax's manner.

Importing the package registers the Gymnasium ids (``wrappers.registration``: ``resp/Corridor-v0``,
``resp/Intersection-v0``) and loads nothing heavy; the names below are imported on first use.

- ``RespParallelEnv`` (``wrappers.pettingzoo_env``): the PettingZoo ``ParallelEnv``; versioned modules
  ``wrappers.envs.corridor_v0`` / ``intersection_v0``;
- ``RespGymEnv`` (``wrappers.gymnasium_env``): the single-agent ``gymnasium.Env`` (one ego among a population);
- ``RespVectorEnv``, ``EgoVectorEnv`` (``wrappers.vector``): gymnasium ``VectorEnv``s over the JAX vector env;
- ``wrappers.sb3`` (optional extra ``sb3``; imported by nothing here): the Stable-Baselines3 ``VecEnv`` over
  ``EgoVectorEnv``;
- ``wrappers.host``: the one host record (packing layout, info keys) and the compiled single-env calls;
- ``wrappers.multiprocess``: a clear error instead of a deadlock in a process forked from one running JAX.

Layering: ``wrappers`` may import ``resp_env``, ``scenarios`` and ``agents``, never ``training``.
"""

from __future__ import annotations

from resp_env.lazy import lazy_exports
from wrappers.multiprocess import install_fork_hook
from wrappers.registration import register_envs

_EXPORTS = {
    "RespParallelEnv": "wrappers.pettingzoo_env",
    "RespGymEnv": "wrappers.gymnasium_env",
    "RespVectorEnv": "wrappers.vector",
    "EgoVectorEnv": "wrappers.vector",
    "ENV_IDS": "wrappers.registration",
}

__all__, __getattr__, __dir__ = lazy_exports("wrappers", _EXPORTS)

install_fork_hook()
register_envs()
