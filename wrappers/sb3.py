"""Stable-Baselines3 face: the JAX ego vector env (``wrappers.vector.EgoVectorEnv``) as an SB3 ``VecEnv``.

Needs the optional extra ``sb3`` (``pip install resp[sb3]``: ``stable-baselines3``); nothing else in ``wrappers``
imports this module::

    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize
    from wrappers.sb3 import make_sb3_vec_env

    venv = VecNormalize(VecMonitor(make_sb3_vec_env("resp/Corridor-v0", num_envs=16, seed=0)))
    PPO("MlpPolicy", venv).learn(100_000)

One compiled step runs every environment (SB3's ``DummyVecEnv`` over ``gymnasium.make(id)`` steps them one by one
in Python). ``SB3VecEnv`` wraps any Gymnasium 1.x vector env with ``AutoresetMode.SAME_STEP`` (SB3's own autoreset)
that reports the ended episode's last observation in ``infos["final_obs"]`` / ``infos["_final_obs"]``:

- ``reset()`` seeds environment b with ``seeds[b]`` of ``seed()`` (SB3 gives ``seed + b``; taken mod 2**32), or a
  fresh seed, so with ``make_sb3_vec_env`` environment b is step for step SB3's ``DummyVecEnv`` over
  ``gymnasium.make(id)`` seeded alike (``tests/test_sb3.py``); per-environment reset options are refused (the
  environments share one reset);
- ``step_wait()`` returns ``dones = terminated | truncated`` and one info dict per environment (the vector env's
  infos at index b) with ``terminal_observation`` and ``TimeLimit.truncated`` where an episode ended;
- ``get_attr`` / ``set_attr`` / ``env_method`` act on the one vector env: its environments share one
  configuration, so an attribute is the same for every index and ``set_attr`` / ``env_method`` must address all
  of them; ``env_is_wrapped`` is False (no Gymnasium wrapper sits around one environment).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode
try:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices
except ImportError as error:  # an optional extra: say how to get it
    raise ImportError("wrappers.sb3 needs Stable-Baselines3: install a CPU torch first, then pip install -e '.[sb3]'"
                      ) from error

SEED_MODULUS = 2**32
_SKIPPED_INFOS = ("final_obs", "final_info")


class SB3VecEnv(VecEnv):
    """SB3 ``VecEnv`` over a same-step-autoreset Gymnasium vector env ``venv`` (module docstring)."""

    def __init__(self, venv: gymnasium.vector.VectorEnv):
        mode = venv.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(f"SB3 resets an environment in the step that ends its episode: the vector env must use "
                             f"AutoresetMode.SAME_STEP, not {mode}")
        self.venv = venv
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)

    # ----- reset / step -------------------------------------------------------------------------------------------
    def reset(self):
        if any(self._options):
            raise ValueError(f"per-environment reset options are not supported (the environments share one reset); "
                             f"got {self._options}")
        seeds = None
        if any(seed is not None for seed in self._seeds):
            if any(seed is None for seed in self._seeds):
                raise ValueError(f"seed every environment or none, got {self._seeds}")
            seeds = [int(seed) % SEED_MODULUS for seed in self._seeds]
        obs, infos = self.venv.reset(seed=seeds)
        self.reset_infos = per_env_infos(infos, self.num_envs)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("call step_async(actions) before step_wait()")
        obs, rewards, terminated, truncated, infos = self.venv.step(self._actions)
        self._actions = None
        dones = np.logical_or(terminated, truncated)
        env_infos = per_env_infos(infos, self.num_envs)
        final_obs = infos.get("final_obs")
        for b in np.nonzero(dones)[0]:
            env_infos[b]["terminal_observation"] = final_obs[b]
            env_infos[b]["TimeLimit.truncated"] = bool(truncated[b] and not terminated[b])
        return obs, np.asarray(rewards, np.float32), dones, env_infos

    def close(self) -> None:
        self.venv.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None] * self.num_envs

    # ----- attributes and methods: the environments share one configuration ---------------------------------------
    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self.venv, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self._check_all(indices, f"set_attr({attr_name!r})")
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        targets = self._check_all(indices, f"env_method({method_name!r})")
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result for _ in targets]

    def env_is_wrapped(self, wrapper_class: type[gymnasium.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def _check_all(self, indices: VecEnvIndices, what: str) -> list[int]:
        targets = list(self._get_indices(indices))
        if sorted(targets) != list(range(self.num_envs)):
            raise ValueError(f"{what} on environments {targets}: the {self.num_envs} environments share one "
                             "configuration, so it applies to all of them (indices=None)")
        return targets


def per_env_infos(infos: dict, n_envs: int) -> list[dict]:
    """Gymnasium's batched infos (arrays with a leading env axis, optional ``_key`` masks, nested dicts) as one dict per
    environment (SB3's form); ``final_obs`` / ``final_info`` and the masks are left out."""
    out: list[dict] = [{} for _ in range(n_envs)]
    for key, value in infos.items():
        if key.startswith("_") or key in _SKIPPED_INFOS:
            continue
        mask = infos.get(f"_{key}")
        if isinstance(value, dict):
            for b, nested in enumerate(per_env_infos(value, n_envs)):
                if mask is None or mask[b]:
                    out[b][key] = nested
            continue
        for b in range(n_envs):
            if mask is None or mask[b]:
                out[b][key] = value[b]
    return out


def make_sb3_vec_env(env_id: str, num_envs: int = 16, seed: int | None = None, **kwargs) -> SB3VecEnv:
    """``SB3VecEnv`` over ``gymnasium.make_vec(env_id, num_envs, vectorization_mode="vector_entry_point",
    autoreset_mode=AutoresetMode.SAME_STEP, **kwargs)`` (the id's keywords: ``max_cycles``, ``others``, ...);
    ``seed``: environment b's first reset gets ``seed + b``."""
    import wrappers  # noqa: F401  (registers the ids)

    venv = gymnasium.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point",
                              autoreset_mode=AutoresetMode.SAME_STEP, **kwargs)
    env = SB3VecEnv(venv)
    if seed is not None:
        env.seed(seed)
    return env
