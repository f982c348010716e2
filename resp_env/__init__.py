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

__all__ = [
    "ACTIVATIONS", "apply_activation", "convexity_floor",
    "CBFParams", "PairRows", "dense_constraint_matrix", "pair_indices", "pair_rows",
    "DESIRED_POLICIES", "DesiredContext", "desired_control",
    "DEFAULT_DT", "clip_control", "control_from_states", "step",
    "FilterDiagnostics", "FilterParams", "FilterQP", "FilterResult", "batched_filter", "build_qp",
    "dense_inequalities", "kkt_residual", "responsibility_filter",
]
