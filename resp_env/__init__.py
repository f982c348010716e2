"""resp_env: the functional JAX core of resp (dynamics, pairwise CBF rows, the responsibility filter, env)."""

from resp_env.activations import ACTIVATIONS, apply_activation, convexity_floor
from resp_env.cbf import CBFParams, PairRows, dense_constraint_matrix, pair_indices, pair_rows
from resp_env.desired import DESIRED_POLICIES, DesiredContext, desired_control
from resp_env.dynamics import DEFAULT_DT, clip_control, control_from_states, step
from resp_env.filter import (
    FilterDiagnostics,
    FilterParams,
    FilterQP,
    FilterResult,
    batched_filter,
    build_qp,
    dense_inequalities,
    kkt_residual,
    responsibility_filter,
)

from resp_env.env import desired_controls, pad_scene, pairwise_clearance, reset, scene_of
from resp_env.env import step as env_step
from resp_env.env_types import ArrivalProcess, EnvParams, EnvState, RewardWeights, StepInfo
from resp_env.gamma_sampler import GammaSampler
from resp_env.observation import observation_size, observe
from resp_env.rollout import (
    StatefulPolicy,
    Trajectory,
    default_policy,
    desired_control_policy,
    episode,
    rollout,
    rollout_episodes,
    rollout_jit,
    sampled_gamma_policy,
)

__all__ = [
    "desired_controls", "pad_scene", "pairwise_clearance", "reset", "scene_of", "env_step",
    "ArrivalProcess", "EnvParams", "EnvState", "RewardWeights", "StepInfo", "GammaSampler",
    "observation_size", "observe",
    "StatefulPolicy", "Trajectory", "default_policy", "desired_control_policy", "episode", "rollout",
    "rollout_episodes", "rollout_jit", "sampled_gamma_policy",
    "ACTIVATIONS", "apply_activation", "convexity_floor",
    "CBFParams", "PairRows", "dense_constraint_matrix", "pair_indices", "pair_rows",
    "DESIRED_POLICIES", "DesiredContext", "desired_control",
    "DEFAULT_DT", "clip_control", "control_from_states", "step",
    "FilterDiagnostics", "FilterParams", "FilterQP", "FilterResult", "batched_filter", "build_qp",
    "dense_inequalities", "kkt_residual", "responsibility_filter",
]
