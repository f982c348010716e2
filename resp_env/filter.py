"""The N-agent responsibility safety filter (the paper's Problem 2).

    min_{u, eps}  sum_i gamma_i |u_i - udes_i|^2 + beta1 |u_i|^2 + beta2 eps^2
    s.t.          G u + h >= -eps 1          (pairwise CBF rows, ``resp_env.cbf``)
                  lower_i <= u_i <= upper_i  (per-component box U_i)
                  eps >= 0

A high gamma_i makes agent i's deviation costly: it is *less* responsible.

Convexity: agent i's Hessian block is ``2 (gamma_i + beta1) I``. Gammas below ``-beta1 + gamma_margin`` are
clamped to that floor before solving, and ``diagnostics.gamma_clamped`` says which were. Absent agents are inert:
their pair rows have ``G = 0, h > 0``, their weight is 1 and their desired control 0, so they output ``u = 0``.

Two solvers share this problem statement: ``"structured"`` (default; a batched primal-dual interior point that
uses the diagonal Hessian and the two-agent pair rows, ``resp_env.structured_qp``) and ``"qpax"`` (the dense
reference, ``qpax.solve_qp_primal``). Both are jit-able, vmap-able and differentiable in gamma, u_des and states.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import qpax
from jaxtyping import Array, Bool, Float, Int

from resp_env.cbf import CBFParams, PairRows, dense_constraint_matrix, pair_indices, pair_rows

SOLVERS = ("structured", "qpax")


class FilterParams(eqx.Module):
    """Static settings of the filter.

    ``u_max`` is the default symmetric box ``|u_c| <= u_max`` used when no per-agent bounds are passed.
    ``iterations`` is the fixed interior-point iteration count of the structured solver (``None``: 10 in float32,
    20 in float64, see ``resp_env.structured_qp``) and qpax's cap (at least 50);
    ``tol`` is the KKT residual under which ``diagnostics.converged`` is set.
    """

    beta1: float = eqx.field(static=True, default=0.1)
    beta2: float = eqx.field(static=True, default=1000.0)
    gamma_margin: float = eqx.field(static=True, default=1e-2)
    u_max: float = eqx.field(static=True, default=5.0)
    cbf: CBFParams = eqx.field(static=True, default=CBFParams())
    solver: str = eqx.field(static=True, default="structured")
    iterations: int | None = eqx.field(static=True, default=None)
    tol: float = eqx.field(static=True, default=1e-3)

    @property
    def gamma_floor(self) -> float:
        return -self.beta1 + self.gamma_margin


class FilterQP(eqx.Module):
    """Problem 2 in structured form for one scene (or a batch, on leading axes).

    Variables ``x = [u_1x, u_1y, ..., u_Nx, u_Ny, eps]`` (n = 2N + 1). Objective ``0.5 x'Hx + f'x`` with diagonal
    ``H = hess_diag (n,)``; pair constraints ``normal_p.(u_i - u_j) + h_p + eps >= 0``; ``lower <= u <= upper``
    (``(N, 2)`` each); ``eps >= 0``.
    """

    hess_diag: Float[Array, "... n"]
    linear: Float[Array, "... n"]
    rows: PairRows
    lower: Float[Array, "... N 2"]
    upper: Float[Array, "... N 2"]


class FilterDiagnostics(eqx.Module):
    """Per-scene solver report (shapes for one scene; batched calls add leading axes).

    - ``iterations ()``: interior-point iterations run.
    - ``converged ()``: ``kkt_residual <= tol`` (computed here, not trusted from the solver).
    - ``kkt_residual ()``: max of stationarity, primal infeasibility, complementarity and dual infeasibility.
    - ``active_pairs (P,)``: present pairs whose constraint binds (within 1e-3, or positive slack needed).
    - ``min_b ()``: smallest barrier value ``|dp|^2 - r^2`` over present pairs (+inf-free: a large number if none).
    - ``min_distance ()``: smallest ``|dp| - r`` over present pairs.
    - ``gamma_clamped (N,)``: agents whose gamma was raised to the convexity floor.
    """

    iterations: Int[Array, ""]
    converged: Bool[Array, ""]
    kkt_residual: Float[Array, ""]
    active_pairs: Bool[Array, "P"]
    min_b: Float[Array, ""]
    min_distance: Float[Array, ""]
    gamma_clamped: Bool[Array, "N"]


class FilterResult(eqx.Module):
    """Safe controls ``u (N, 2)``, slack ``slack ()`` and diagnostics."""

    u: Float[Array, "N 2"]
    slack: Float[Array, ""]
    diagnostics: FilterDiagnostics


NO_PAIR_VALUE = 1e6


def default_bounds(n_agents: int, params: FilterParams, dtype) -> tuple[Array, Array]:
    upper = jnp.full((n_agents, 2), params.u_max, dtype)
    return -upper, upper


def build_qp(
    u_des: Float[Array, "N 2"],
    states: Float[Array, "N 4"],
    gamma: Float[Array, "N"],
    present: Bool[Array, "N"],
    radii: Float[Array, "N"],
    params: FilterParams,
    lower: Float[Array, "N 2"] | None = None,
    upper: Float[Array, "N 2"] | None = None,
) -> tuple[FilterQP, Bool[Array, "N"]]:
    """Assemble the structured QP of one scene; also returns which gammas hit the convexity floor."""
    n_agents = states.shape[0]
    dtype = states.dtype
    if lower is None or upper is None:
        lower, upper = default_bounds(n_agents, params, dtype)
    floor = params.gamma_floor
    clamped = present & (gamma < floor)
    gamma_eff = jnp.where(present, jnp.maximum(gamma, floor), 1.0)
    u_des = jnp.where(present[:, None], u_des, 0.0)
    # Absent agents get a box that always contains 0, so they are feasible and inert.
    lower = jnp.where(present[:, None], lower, -1.0).astype(dtype)
    upper = jnp.where(present[:, None], upper, 1.0).astype(dtype)
    weight = 2.0 * (gamma_eff + params.beta1)
    hess_u = jnp.repeat(weight, 2)
    hess = jnp.concatenate([hess_u, jnp.full((1,), 2.0 * params.beta2, dtype)])
    lin_u = (-2.0 * gamma_eff[:, None] * u_des).reshape(-1)
    lin = jnp.concatenate([lin_u, jnp.zeros((1,), dtype)])
    rows = pair_rows(states, radii, present, params.cbf)
    return FilterQP(hess_diag=hess.astype(dtype), linear=lin.astype(dtype), rows=rows, lower=lower, upper=upper), clamped


def dense_inequalities(qp: FilterQP) -> tuple[Array, Array]:
    """All inequalities as ``A x <= c`` (qpax/OSQP form): pair rows, upper box, lower box, ``-eps <= 0``.

    Shapes: ``A (P + 4N + 1, 2N + 1)``, ``c (P + 4N + 1,)``.
    """
    n = qp.hess_diag.shape[-1]
    n_u = n - 1
    g = dense_constraint_matrix(qp.rows)  # (P, 2N)
    n_pairs = g.shape[0]
    dtype = qp.hess_diag.dtype
    pair_a = -jnp.concatenate([g, jnp.ones((n_pairs, 1), dtype)], axis=1)
    eye = jnp.eye(n_u, n, dtype=dtype)
    eps_row = jnp.zeros((1, n), dtype).at[0, -1].set(-1.0)
    a = jnp.concatenate([pair_a, eye, -eye, eps_row], axis=0)
    c = jnp.concatenate([qp.rows.h, qp.upper.reshape(-1), -qp.lower.reshape(-1), jnp.zeros((1,), dtype)])
    return a, c


def kkt_residual(qp: FilterQP, x: Float[Array, "n"], duals: Float[Array, "m"]) -> Float[Array, ""]:
    """Max-norm KKT residual of ``x`` with inequality multipliers ``duals`` (ordered as ``dense_inequalities``)."""
    a, c = dense_inequalities(qp)
    stationarity = qp.hess_diag * x + qp.linear + a.T @ duals
    gap = c - a @ x
    return jnp.max(
        jnp.stack(
            [
                jnp.max(jnp.abs(stationarity)),
                jnp.max(jnp.maximum(-gap, 0.0)),
                jnp.max(jnp.abs(duals * gap)),
                jnp.max(jnp.maximum(-duals, 0.0)),
            ]
        )
    )


def _solve_qpax(qp: FilterQP, params: FilterParams) -> tuple[Array, Array, Array]:
    a, c = dense_inequalities(qp)
    n = qp.hess_diag.shape[0]
    dtype = qp.hess_diag.dtype
    q_mat = jnp.diag(qp.hess_diag)
    a_eq = jnp.zeros((0, n), dtype)
    b_eq = jnp.zeros((0,), dtype)
    x = qpax.solve_qp_primal(q_mat, qp.linear, a_eq, b_eq, a, c, solver_tol=1e-8, max_iter=max(params.iterations or 0, 50))
    # Duals and iteration count for the diagnostics only (no gradient needed through them).
    _, _, z, _, _, iters = qpax.solve_qp(
        *jax.lax.stop_gradient((q_mat, qp.linear, a_eq, b_eq, a, c)), solver_tol=1e-8, max_iter=max(params.iterations or 0, 50)
    )
    return x, z, iters


def solve(qp: FilterQP, params: FilterParams) -> tuple[Array, Array, Array]:
    """Solve one structured QP; returns primal ``x (n,)``, duals ``(m,)`` (dense ordering) and iterations."""
    if params.solver == "qpax":
        return _solve_qpax(qp, params)
    if params.solver == "structured":
        from resp_env.structured_qp import solve_structured

        return solve_structured(qp, params)
    raise ValueError(f"unknown filter solver {params.solver!r}; choose one of {', '.join(SOLVERS)}")


def _result(
    qp: FilterQP, clamped: Array, x: Array, duals: Array, iters: Array, present: Array, params: FilterParams
) -> FilterResult:
    """Controls, slack and diagnostics of one solved scene."""
    from resp_env.structured_qp import structured_kkt_residual

    n_agents = present.shape[0]
    u = x[: 2 * n_agents].reshape(n_agents, 2)
    u = jnp.where(present[:, None], u, 0.0)
    slack = x[-1]
    rows = qp.rows
    x_ng = jax.lax.stop_gradient(x)
    u_ng = x_ng[: 2 * n_agents].reshape(n_agents, 2)
    ii, jj = pair_indices(n_agents)
    constraint = jnp.sum(rows.normal * (u_ng[ii] - u_ng[jj]), -1) + rows.h
    active = rows.present & (constraint + x_ng[-1] <= 1e-3)
    residual = structured_kkt_residual(jax.lax.stop_gradient(qp), x_ng, jax.lax.stop_gradient(duals))
    big = jnp.asarray(NO_PAIR_VALUE, x.dtype)
    diagnostics = FilterDiagnostics(
        iterations=jnp.asarray(iters, jnp.int32),
        converged=residual <= params.tol,
        kkt_residual=residual,
        active_pairs=active,
        min_b=jnp.min(jnp.where(rows.present, rows.b, big), initial=NO_PAIR_VALUE),
        min_distance=jnp.min(jnp.where(rows.present, rows.distance, big), initial=NO_PAIR_VALUE),
        gamma_clamped=clamped,
    )
    return FilterResult(u=u, slack=slack, diagnostics=diagnostics)


def responsibility_filter(
    u_des: Float[Array, "N 2"],
    states: Float[Array, "N 4"],
    gamma: Float[Array, "N"],
    present: Bool[Array, "N"],
    radii: Float[Array, "N"],
    params: FilterParams = FilterParams(),
    lower: Float[Array, "N 2"] | None = None,
    upper: Float[Array, "N 2"] | None = None,
) -> FilterResult:
    """Project the desired controls of one scene onto the safe set: ``proj(u_des; x, gamma)``.

    Shapes: ``u_des (N, 2)``, ``states (N, 4)`` rows ``[px, py, vx, vy]``, ``gamma (N,)``, ``present (N,)``,
    ``radii (N,)`` (disc radius per agent, m), optional per-agent boxes ``lower, upper (N, 2)``.
    For a batch of scenes use ``batched_filter`` or ``jax.vmap`` (the same computation).
    """
    qp, clamped = build_qp(u_des, states, gamma, present, radii, params, lower, upper)
    x, duals, iters = solve(qp, params)
    return _result(qp, clamped, x, duals, iters, present, params)


def batched_filter(
    u_des: Float[Array, "B N 2"],
    states: Float[Array, "B N 4"],
    gamma: Float[Array, "B N"],
    present: Bool[Array, "B N"],
    radii: Float[Array, "B N"],
    params: FilterParams = FilterParams(),
    lower: Float[Array, "B N 2"] | None = None,
    upper: Float[Array, "B N 2"] | None = None,
) -> FilterResult:
    """``responsibility_filter`` over a leading batch axis of scenes (every output gains a leading ``B``).

    It is a plain ``jax.vmap``: under vmap the structured solver folds the mapped axis into its batch-last kernel
    (``structured_qp``'s ``custom_vmap``), so nested or outer vmaps (e.g. over environments) run it too.
    """
    return jax.vmap(responsibility_filter, in_axes=(0, 0, 0, 0, 0, None, 0, 0))(
        u_des, states, gamma, present, radii, params, lower, upper
    )
