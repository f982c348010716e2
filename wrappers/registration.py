"""The Gymnasium ids of resp, registered by ``register_envs`` (run on ``import wrappers``, and by the
``gymnasium.envs`` entry point that pyproject declares for Gymnasium versions that load plugins).

Gymnasium >= 1.0 loads no plugins: in a fresh interpreter use ``gymnasium.make("wrappers:resp/Corridor-v0")``
(Gymnasium imports ``wrappers`` first) or ``import wrappers`` before ``gymnasium.make("resp/Corridor-v0")``.

Each id is a versioned module of ``wrappers.envs`` seen through the single-agent view
(``wrappers.gymnasium_env.make_env``); its vector entry point is ``wrappers.vector.EgoVectorEnv``
(``make_vector_env``), so ``gymnasium.make_vec(id, num_envs=n, vectorization_mode="vector_entry_point")`` is one
compiled step for all n environments.
"""

from __future__ import annotations

import pkgutil
import re
from pathlib import Path
from typing import Any

VERSIONED_NAME = re.compile(r"([a-z][a-z0-9_]*)_v(\d+)")


def versioned_modules() -> tuple[str, ...]:
    """The versioned env modules of ``wrappers.envs`` (``<name>_v<version>.py``), found by name without
    importing them (this runs on ``import wrappers``)."""
    folder = Path(__file__).resolve().parent / "envs"
    return tuple(sorted(m.name for m in pkgutil.iter_modules([str(folder)]) if VERSIONED_NAME.fullmatch(m.name)))


def gymnasium_id(module: str) -> str:
    """The Gymnasium id of a versioned module: ``priority_intersection_v0`` -> ``resp/PriorityIntersection-v0``."""
    name, version = VERSIONED_NAME.fullmatch(module).groups()
    return f"resp/{''.join(part.capitalize() for part in name.split('_'))}-v{version}"


ENV_IDS = {gymnasium_id(module): module for module in versioned_modules()}
ID_DEFAULTS = {
    # The priority task's other agents follow the scripted priority rule (wrappers.population): the ego learns
    # among courteous drivers, and "every agent scripted" is the ego acting with the rule itself.
    "resp/PriorityIntersection-v0": {"others": "priority_rule"},
}


def register_envs() -> None:
    """Register every id of ``ENV_IDS`` with Gymnasium (again registering is a no-op)."""
    import gymnasium

    for env_id, version in ENV_IDS.items():
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point="wrappers.gymnasium_env:make_env",
            vector_entry_point="wrappers.registration:make_vector_env",
            kwargs={"version": version, **ID_DEFAULTS.get(env_id, {})},
        )


def make_vector_env(num_envs: int, version: str, ego_slot: int | None = None, others: Any = "law",
                    action_scale: str = "normalised", render_mode: str | None = None,
                    autoreset_mode: Any = "same_step", **keywords):
    """The vector entry point: ``EgoVectorEnv`` of ``num_envs`` copies of ``make_env(version, **keywords)``.

    ``autoreset_mode``: ``gymnasium.vector.AutoresetMode.SAME_STEP`` (default) or ``NEXT_STEP`` (the enum or its
    name, ``"next_step"``). Gymnasium 1.x refuses ``vector_kwargs`` in ``vector_entry_point`` mode, so it is a
    keyword of ``make_vec`` itself: ``make_vec(id, n, vectorization_mode="vector_entry_point",
    autoreset_mode=AutoresetMode.NEXT_STEP)``."""
    if render_mode is not None:
        raise ValueError("the JAX vector env does not render; use vectorization_mode='sync' to render each env")
    # Deferred on purpose: this module is gymnasium's plugin entry point ("gymnasium.envs"), imported by every
    # `import gymnasium`; registering the ids must not import JAX and the envs.
    from wrappers.gymnasium_env import versioned_config
    from wrappers.vector import EgoVectorEnv

    scenario, params = versioned_config(version, **keywords)
    return EgoVectorEnv(scenario, params, n_envs=num_envs, ego_slot=ego_slot, others=others,
                        action_scale=action_scale, autoreset_mode=autoreset_mode)
