"""Where the other agents' gamma comes from in the single-agent view (``EgoCore.population``), by name.

- ``"law"`` (default): the gamma the scene's law samples (``EnvParams.gamma``): the env's own behaviour;
- ``"priority_rule"``: the priority task's scripted rule (``agents.priority_rule``: gamma follows the agent's
  priority relative to its neighbours'), the default others of ``resp/PriorityIntersection-v0``;
- ``"fixed:VALUE"`` (or a number): every other agent at that gamma (``agents.policies.FixedGammaPolicy``);
- a trained responsibility policy ``RUN`` (a training run folder or checkpoint stem), loaded through
  ``agents.policies.load_policy`` (``agents`` loads models without the training stack);
- a ``resp_env.rollout.StatefulPolicy`` object, used as it is.
"""

from __future__ import annotations

from typing import Any

from resp_env.env_types import EnvParams
from agents.policies import FixedGammaPolicy, load_policy
from agents.priority_rule import PriorityRulePolicy

LAW = "law"
PRIORITY_RULE = "priority_rule"


def load_population(source: Any, params: EnvParams):
    """The population policy of ``source`` (module docstring); ``None`` stands for the scene's law."""
    if source is None or source == LAW:
        return None
    if source == PRIORITY_RULE:
        return PriorityRulePolicy()

    if isinstance(source, (int, float)) and not isinstance(source, bool):
        policy = FixedGammaPolicy(float(source))
    elif isinstance(source, str):
        policy = load_policy(source)
    else:
        policy = source
    mode = getattr(policy, "action_mode", None)
    if mode is not None and mode != params.action_mode:
        raise ValueError(f"others={source!r} acts in {mode!r} mode; the env's action_mode is {params.action_mode!r}")
    return policy
