"""resp_env: the functional JAX core of resp (dynamics, pairwise CBF rows, the responsibility filter, env).

The names a user needs, imported on first use (``import resp_env`` itself loads nothing heavy); everything else
stays in its module (``resp_env.filter.build_qp``, ``resp_env.cbf.pair_rows``, ...). See docs/api.md.

- filter: ``responsibility_filter``, ``batched_filter``, ``filter_scene`` (the filter on one ``FilterInputs``),
  ``FilterInputs``, ``FilterParams``, ``FilterResult``, ``FilterDiagnostics``, ``CBFParams``;
- scenes: ``Scene`` (what ``reset`` starts from), ``SceneSample`` (what models condition on);
- env: ``reset``, ``env_step``, ``desired_controls``, ``observe``, ``EnvParams``, ``EnvState``, ``StepInfo``,
  ``ArrivalProcess``, ``RewardWeights``, ``GammaSampler``, ``VectorEnv`` (the pure JAX vector env; the host
  adapters, PettingZoo, Gymnasium and numpy vector envs, live in the ``wrappers`` package);
- rollouts: ``rollout``, ``rollout_jit``, ``rollout_episodes``, ``rollout_in_chunks``, ``replay_worlds`` (a batch of
  worlds, each from its own scene with its own policy), ``episode``, ``Trajectory``, ``StatefulPolicy``,
  ``default_policy``, ``sampled_gamma_policy``, ``desired_control_policy``, ``export_gif``;
- constants: ``DEFAULT_DT``, ``ACTIVATIONS``, ``DESIRED_POLICIES``.

Importing it turns on jax's persistent compilation cache (``resp_env.compilation_cache``; off with
``RESP_COMPILATION_CACHE=0``) and, when asked with ``RESP_SMALL_LOOP_BYTES=262144`` and before jax's CPU backend
starts, lets XLA run small loops as one kernel (``resp_env.cpu_loops``: faster batch-1 steps, slower compiles).
"""

from __future__ import annotations

from resp_env.compilation_cache import configure as _configure_compilation_cache
from resp_env.cpu_loops import configure as _configure_cpu_loops
from resp_env.lazy import lazy_exports

_configure_compilation_cache()  # persistent XLA cache on by default (resp_env.compilation_cache)
_configure_cpu_loops()  # batch-1 filter loops as one XLA kernel (resp_env.cpu_loops)

_EXPORTS = {
    "responsibility_filter": "resp_env.filter",
    "batched_filter": "resp_env.filter",
    "filter_scene": "resp_env.filter",
    "FilterInputs": "resp_env.filter",
    "FilterParams": "resp_env.filter",
    "FilterResult": "resp_env.filter",
    "FilterDiagnostics": "resp_env.filter",
    "CBFParams": "resp_env.cbf",
    "Scene": "resp_env.types",
    "SceneSample": "resp_env.sample",
    "reset": "resp_env.env",
    "env_step": "resp_env.env:step",
    "desired_controls": "resp_env.env",
    "observe": "resp_env.observation",
    "EnvParams": "resp_env.env_types",
    "EnvState": "resp_env.env_types",
    "StepInfo": "resp_env.env_types",
    "ArrivalProcess": "resp_env.env_types",
    "RewardWeights": "resp_env.env_types",
    "GammaSampler": "resp_env.gamma_sampler",
    "VectorEnv": "resp_env.vector",
    "rollout": "resp_env.rollout",
    "rollout_jit": "resp_env.rollout",
    "rollout_episodes": "resp_env.rollout",
    "rollout_in_chunks": "resp_env.rollout",
    "replay_worlds": "resp_env.rollout",
    "episode": "resp_env.rollout",
    "Trajectory": "resp_env.rollout",
    "StatefulPolicy": "resp_env.rollout",
    "default_policy": "resp_env.rollout",
    "sampled_gamma_policy": "resp_env.rollout",
    "desired_control_policy": "resp_env.rollout",
    "export_gif": "resp_env.env_export",
    "DEFAULT_DT": "resp_env.dynamics",
    "ACTIVATIONS": "resp_env.activations",
    "DESIRED_POLICIES": "resp_env.desired",
}

__all__, __getattr__, __dir__ = lazy_exports("resp_env", _EXPORTS)
