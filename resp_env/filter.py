"""The N-agent responsibility safety filter (the paper's Problem 2).

    min_{u, eps}  (1 / W) sum_i [gamma_i |u_i - udes_i|^2 + beta1 |u_i|^2] + beta2 eps^2
    s.t.          G u + h >= -eps 1          (pairwise CBF rows, ``resp_env.cbf``)
                  lower_i <= u_i <= upper_i  (per-component box U_i)
                  eps >= 0

with ``W = max_i (gamma_i + beta1)`` over present agents. A high gamma_i makes agent i's deviation costly: it
is *less* responsible. Dividing the agents' terms by ``W`` changes nothing about how the deviation is shared
(only ratios of weights matter) but makes the problem scale-free: the least responsible agent's weight is 1, so
``beta2`` is the price of the slack *relative to the costliest deviation*, and the slack stays a last resort
for every gamma (with the paper's unnormalised objective a fixed beta2 = 1000 became cheaper than deviating once
gamma >~ 100, and agents collided). It also keeps the Hessian in ``[2 (gamma_floor + beta1) / W, 2]``, which
is what lets float32 solve scenes with large gamma.

Gamma range: ``[gamma_floor, gamma_max]`` (``gamma_range``; defaults ``[-0.09, 1e4]``). Convexity needs
``gamma_i > -beta1`` (agent i's Hessian block is ``2 (gamma_i + beta1) I / W``); gammas outside the range are
clipped into it before solving, and ``diagnostics.gamma_clamped`` says which were. The env's action space is
this range (``resp_env.env_types.GAMMA_RANGE``). Absent agents are inert: their pair rows have ``G = 0,
h > 0``, their weight is 1 and their desired control 0, so they output ``u = 0``. Without pair rows (N = 1, or
fewer than two agents present) the solution is the closed form ``clip(gamma_i / (gamma_i + beta1) udes_i)``.

Three objectives (``FilterParams.objective``) differ only in what the ``beta1`` term pulls toward, ``beta1 |u_i -
r_i|^2`` (``beta1_reference``), so the Hessian, the weights ``gamma_i + beta1`` and the solver are the same:

- ``"paper"`` (default): ``r_i = 0``, as written above. Where no row binds, ``u_i = gamma_i / (gamma_i + beta1)
  udes_i``: a low gamma scales the WHOLE desired control down, its turning (lateral) part too, so a responsible
  agent in a turn leaves its lane.
- ``"along_track"``: ``r_i`` is the part of ``udes_i`` across agent i's velocity (faded in with speed). Where no row
  binds, that lateral part is kept whole and only the part along the velocity is scaled by ``gamma_i / (gamma_i +
  beta1)``: gamma still acts as a per-agent gain on how hard the agent accelerates (the paper's identifying
  channel: a yielder drives slower than desired) but never on whether it follows its lane. Binding rows share
  their correction by the same weights as under the paper's objective.
- ``"constraint_only"``: ``beta1 -> 0``, so ``u_i = udes_i`` wherever no row binds and gamma acts only through
  binding rows.

No unconverged solve is returned silently. ``diagnostics.converged`` is a scale-relative KKT test
(``resp_env.structured_qp.scaled_residual`` below a per-dtype tolerance, finite outputs). The structured solver
re-solves a batch's failures with more iterations (in float64 when JAX has it enabled) and reports
``diagnostics.resolved``; a scene that still fails gets the safe fallback (``safe_fallback``): the clipped
desired control when it satisfies every CBF row, else for every agent the control in its box that maximises
the violation-weighted sum of its violated rows, each agent pushed along its own coefficient in them (for
difference rows: maximal braking along the lines of centres of the pairs in conflict; agents in no conflict
coast, ``u = 0`` clipped into the box). ``diagnostics.fallback`` says so.

Two solvers share this problem statement: ``"structured"`` (default; a batched primal-dual interior point that
uses the diagonal Hessian and the two-agent pair rows, ``resp_env.structured_qp``) and ``"qpax"`` (the dense
reference, ``qpax.solve_qp_primal``). Both are jit-able, vmap-able and differentiable in gamma, u_des and states.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import qpax
from jaxtyping import Array, Bool, Float, Int

from resp_env import pruning
from resp_env.cbf import (CBFParams, PairRows, dense_constraint_matrix, inert_absent, known_fields, pair_condition,
                          pair_indices, pair_rows)
from resp_env.pair_barriers import pair_incidence_of

from resp_env.names import DEFAULT_SOLVER, OBJECTIVES, SOLVERS  # the one spelling of the names
from resp_env.structured_qp import solve_structured
from resp_env.structured_qp import default_tolerance, structured_kkt_residual
GAMMA_MAX = 1e4
# beta1 at or below this leaves the unconstrained optimum u0 = gamma / (gamma + beta1) udes within 1e-4 / gamma of
# udes: gamma acts only through binding rows (the "constraint_only" objective); above it, the paper's.
CONSTRAINT_ONLY_BETA1 = 1e-4
# The along_track objective's speed scale (m/s): below it the heading is uncertain and the beta1 term fades back to the
# paper's (pull toward 0); at 3 v_ref and above, 90% of the lateral part of u_des is kept whatever gamma.
ALONG_TRACK_REFERENCE_SPEED = 0.5
# The constraint-only objective's numbers (``FilterParams.with_objective``): with gamma_margin as small, u = clip(u_des)
# within 1e-3 wherever no row binds.
CONSTRAINT_ONLY_SETTING = 1e-6


class FilterParams(eqx.Module):
    """Static settings of the filter.

    ``beta2`` is the slack's weight relative to the largest agent weight (the objective is normalised, see the
    module docstring). ``gamma_margin`` keeps gamma above the convexity limit ``-beta1``; ``gamma_max`` caps it.
    ``u_max`` is the default symmetric box ``|u_c| <= u_max`` used when no per-agent bounds are passed.
    ``iterations`` is the fixed interior-point iteration count of the structured solver (``None``: 10 in float32,
    20 in float64, see ``resp_env.structured_qp``) and qpax's cap (at least 50);
    ``tol`` is the scale-relative KKT residual under which ``diagnostics.converged`` is set (``None``: 3e-4 in
    float32, 1e-8 in float64, ``resp_env.structured_qp.default_tolerance``). ``resolve``: re-solve failures
    (structured solver); ``safe_fallback``: replace a solve that still fails by the safe fallback.
    ``objective`` names the objective these numbers make (``OBJECTIVES``, module docstring): ``"paper"`` (``beta1 >
    CONSTRAINT_ONLY_BETA1``: gamma also shrinks u_des), ``"along_track"`` (the same numbers: gamma shrinks only the
    part of u_des along the agent's velocity) or ``"constraint_only"`` (``beta1 <= CONSTRAINT_ONLY_BETA1``: gamma
    acts only through binding rows); a name the numbers contradict is refused.
    ``neighbours``: pair pruning (``resp_env.pruning``): each agent keeps rows with its ``neighbours`` nearest
    agents by closest-approach gap within ``neighbour_horizon`` seconds (``None``, the default: every pair);
    pruned pairs are checked at the solution and re-solved with when one would have bound.
    """

    beta1: float = eqx.field(static=True, default=0.1)
    beta2: float = eqx.field(static=True, default=1000.0)
    gamma_margin: float = eqx.field(static=True, default=1e-2)
    gamma_max: float = eqx.field(static=True, default=GAMMA_MAX)
    u_max: float = eqx.field(static=True, default=5.0)
    cbf: CBFParams = eqx.field(static=True, default=CBFParams())
    solver: str = eqx.field(static=True, default=DEFAULT_SOLVER)
    iterations: int | None = eqx.field(static=True, default=None)
    tol: float | None = eqx.field(static=True, default=None)
    resolve: bool = eqx.field(static=True, default=True)
    safe_fallback: bool = eqx.field(static=True, default=True)
    objective: str = eqx.field(static=True, default="paper")
    neighbours: int | None = eqx.field(static=True, default=None)
    neighbour_horizon: float = eqx.field(static=True, default=3.0)

    def __check_init__(self) -> None:
        if self.neighbours is not None and (not isinstance(self.neighbours, int) or self.neighbours < 1):
            raise ValueError(f"filter neighbours must be a positive integer or None (every pair); got {self.neighbours!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"unknown filter objective {self.objective!r}; choose one of {', '.join(OBJECTIVES)}")
        numeric = isinstance(self.beta1, (int, float))  # a traced beta1 is checked where it is made
        if numeric and (self.objective == "constraint_only") != (self.beta1 <= CONSTRAINT_ONLY_BETA1):
            raise ValueError(f"filter objective {self.objective!r} with beta1 = {self.beta1:g}: 'constraint_only' "
                             f"needs beta1 <= {CONSTRAINT_ONLY_BETA1:g}, 'paper' and 'along_track' beta1 above it")

    def to_dict(self) -> dict:
        """Every field, JSON-able, with ``cbf`` nested (lossless: ``FilterParams.from_dict(p.to_dict()) == p``)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        values["cbf"] = self.cbf.to_dict()
        return values

    @classmethod
    def from_dict(cls, values: dict) -> "FilterParams":
        """Inverse of ``to_dict``; missing fields take their defaults, unknown ones raise ``ValueError``. A dict
        written before ``objective`` existed gets the objective its ``beta1`` makes (the only place it is inferred)."""
        values = known_fields(cls, values)
        if isinstance(values.get("cbf"), dict):
            values["cbf"] = CBFParams.from_dict(values["cbf"])
        if "objective" not in values:  # saved by an earlier version
            beta1 = values.get("beta1", cls.beta1)
            values["objective"] = "constraint_only" if beta1 <= CONSTRAINT_ONLY_BETA1 else "paper"
        return cls(**values)

    def with_objective(self, objective: str) -> "FilterParams":
        """This filter under ``objective``: ``"constraint_only"`` sets ``beta1 = gamma_margin =
        CONSTRAINT_ONLY_SETTING``; ``"paper"`` and ``"along_track"`` keep the numbers of a filter under either of
        them and give a constraint-only one the defaults' ``beta1`` and ``gamma_margin``. The rows, solver and
        pruning are kept."""
        if objective not in OBJECTIVES:
            raise ValueError(f"unknown filter objective {objective!r}; choose one of {', '.join(OBJECTIVES)}")
        if objective == self.objective:
            return self
        if objective == "constraint_only":
            return dataclasses.replace(self, beta1=CONSTRAINT_ONLY_SETTING, gamma_margin=CONSTRAINT_ONLY_SETTING,
                                       objective=objective)
        if self.objective != "constraint_only":  # paper <-> along_track: the same numbers, another reference
            return dataclasses.replace(self, objective=objective)
        default = FilterParams()
        return dataclasses.replace(self, beta1=default.beta1, gamma_margin=default.gamma_margin, objective=objective)

    @property
    def gamma_floor(self) -> float:
        return round(-self.beta1 + self.gamma_margin, 12)  # -0.09, not -0.09000000000000001

    @property
    def gamma_range(self) -> tuple[float, float]:
        """``(gamma_floor, gamma_max)``: gammas are clipped into it before solving."""
        return (self.gamma_floor, self.gamma_max)


class FilterQP(eqx.Module):
    """Problem 2 in structured form for one scene (or a batch, on leading axes).

    Variables ``x = [u_1x, u_1y, ..., u_Nx, u_Ny, eps]`` (n = 2N + 1). Objective ``0.5 x'Hx + f'x`` with diagonal
    ``H = hess_diag (n,)`` (agents' entries normalised by ``W``, module docstring); pair constraints
    ``coef_i[p].u_i + coef_j[p].u_j + h_p + eps >= 0`` (``PairRows``); ``lower <= u <= upper``
    (``(N, 2)`` each); ``eps >= 0``.
    """

    hess_diag: Float[Array, "... n"]
    linear: Float[Array, "... n"]
    rows: PairRows
    lower: Float[Array, "... N 2"]
    upper: Float[Array, "... N 2"]


class FilterDiagnostics(eqx.Module):
    """Per-scene solver report (shapes for one scene; batched calls add leading axes).

    - ``iterations ()``: interior-point iterations of the first pass (0 without pair rows).
    - ``converged ()``: finite and ``relative_residual <= tol`` (computed here, not trusted from the solver).
    - ``kkt_residual ()``: max of stationarity, primal infeasibility, complementarity and dual infeasibility of
      the solver's point (absolute, in the normalised problem; ``inf`` if not finite).
    - ``relative_residual ()``: the same conditions, each relative to its own scale
      (``resp_env.structured_qp.scaled_residual``; ``inf`` if not finite).
    - ``resolved ()``: the first pass missed ``tol`` and the scene was re-solved.
    - ``fallback ()``: the solve did not converge and ``u`` is the safe fallback (module docstring).
    - ``active_pairs (P,)``: present pairs whose constraint binds (within 1e-3, or positive slack needed).
    - ``min_b ()``: smallest barrier value ``|dp|^2 - r^2`` over present pairs (+inf-free: a large number if none).
    - ``min_distance ()``: smallest ``|dp| - r`` over present pairs.
    - ``gamma_clamped (N,)``: agents whose gamma was raised to the convexity floor.
    - ``pruned_violation ()``: pair pruning (``FilterParams.neighbours``) left out a pair whose row the first
      solution violated (it would have bound); the scene was re-solved with it (always ``False`` unpruned).

    With pruning, ``active_pairs``, ``min_b`` and ``min_distance`` still cover all C(N,2) pairs.
    """

    iterations: Int[Array, ""]
    converged: Bool[Array, ""]
    kkt_residual: Float[Array, ""]
    relative_residual: Float[Array, ""]
    resolved: Bool[Array, ""]
    fallback: Bool[Array, ""]
    active_pairs: Bool[Array, "P"]
    min_b: Float[Array, ""]
    min_distance: Float[Array, ""]
    gamma_clamped: Bool[Array, "N"]
    pruned_violation: Bool[Array, ""]


class FilterResult(eqx.Module):
    """Safe controls ``u (N, 2)``, slack ``slack ()`` and diagnostics."""

    u: Float[Array, "N 2"]
    slack: Float[Array, ""]
    diagnostics: FilterDiagnostics


class FilterInputs(eqx.Module):
    """Everything the filter is told about one scene (a batch: the same on leading axes), the one type every
    internal step takes (``build_qp``, the pruned solve, ``binding_pairs``): a new input is a new field here.

    ``u_des (N, 2)``, ``states (N, 4)`` rows ``[px, py, vx, vy]``, ``gamma (N,)``, ``present (N,)``, ``radii (N,)``
    (disc radius per agent, m); optional per-agent boxes ``lower, upper (N, 2)`` (default ``+-u_max``), disc
    centres ``offsets (N, K, 2)`` relative to each agent's centre (world frame, ``resp_env.geometry``), and the
    paths ahead ``paths (N, W, 2)`` with ``path_mask (N, W)`` (the ``conflict_point`` kind's; ignored by the
    others)."""

    u_des: Float[Array, "N 2"]
    states: Float[Array, "N 4"]
    gamma: Float[Array, "N"]
    present: Bool[Array, "N"]
    radii: Float[Array, "N"]
    lower: Float[Array, "N 2"] | None = None
    upper: Float[Array, "N 2"] | None = None
    offsets: Float[Array, "N K 2"] | None = None
    paths: Float[Array, "N W 2"] | None = None
    path_mask: Bool[Array, "N W"] | None = None

    @property
    def n_agents(self) -> int:
        return self.states.shape[-2]

    def fields(self) -> tuple:
        """The fields in declaration order (``FilterInputs(*inputs.fields())`` rebuilds it)."""
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self))

    def sanitised(self) -> tuple[Array, Array, "FilterInputs"]:
        """``(inputs_finite (), agent_finite (N,), copy)``: every non-finite entry of a float input replaced by 0.

        A scene with a non-finite input of a present agent (or box) is solved on this finite copy, reported
        unconverged and given the fallback. Solving the copy, not the raw input, is what keeps gradients finite: a
        NaN inside the solve would turn every zero cotangent of the batch's shared parameters into NaN."""
        agent_finite = jnp.ones(self.present.shape, bool)
        cleaned = {}
        for field in dataclasses.fields(self):  # every float input, so a new field is checked without a list here
            a = getattr(self, field.name)
            if a is None or not jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating):
                continue
            finite = jnp.isfinite(a)
            agent_finite = agent_finite & jnp.all(finite.reshape(finite.shape[0], -1), axis=1)
            cleaned[field.name] = jnp.where(finite, a, jnp.zeros((), jnp.asarray(a).dtype))
        agent_finite = agent_finite | ~self.present
        return jnp.all(agent_finite), agent_finite, dataclasses.replace(self, **cleaned)


NO_PAIR_VALUE = 1e6


def beta1_reference(u_des: Float[Array, "N 2"], states: Float[Array, "N 4"], objective: str) -> Float[Array, "N 2"]:
    """The control ``r`` that the ``beta1`` term ``beta1 |u - r|^2`` pulls each agent toward (module docstring).

    ``"paper"`` and ``"constraint_only"``: ``r = 0``. ``"along_track"``: the part of ``u_des`` across the agent's
    velocity ``v``, faded in with speed, ``r = |v|^2 / (|v|^2 + v_ref^2) (u_des - (u_des . v) v / |v|^2)`` with
    ``v_ref = ALONG_TRACK_REFERENCE_SPEED`` (smooth in ``v``; ``r -> 0`` at rest, where the heading is undefined,
    and the lateral part of ``u_des`` above a few ``v_ref``)."""
    if objective != "along_track":
        return jnp.zeros_like(u_des)
    velocity = states[..., 2:4]
    speed_sq = jnp.sum(velocity * velocity, axis=-1, keepdims=True)
    along = jnp.sum(u_des * velocity, axis=-1, keepdims=True)
    return (speed_sq * u_des - along * velocity) / (speed_sq + ALONG_TRACK_REFERENCE_SPEED**2)


def unconstrained_optimum(
    u_des: Float[Array, "N 2"], states: Float[Array, "N 4"], gamma: Float[Array, "N"], params: FilterParams,
) -> Float[Array, "N 2"]:
    """Each agent's optimum where no row binds, before the box: ``u0 = (gamma u_des + beta1 r) / (gamma + beta1)``
    (``beta1_reference``): ``gamma / (gamma + beta1) u_des`` under the paper's objective; under ``"along_track"``
    the part across the velocity kept whole and the part along it scaled by ``gamma / (gamma + beta1)``. The one
    formula for every caller that needs the filter's answer without rows (the no-filter ablation, the binding
    test). ``gamma`` is used as given (clip it into ``params.gamma_range`` first)."""
    return _pull(u_des, states, gamma, params) / (gamma[..., None] + params.beta1)


def _pull(u_des, states, gamma, params: FilterParams):
    """``gamma u_des + beta1 r``: minus half the linear term of agent i's objective before the ``1 / W`` scaling."""
    return gamma[..., None] * u_des + params.beta1 * beta1_reference(u_des, states, params.objective)


def default_bounds(n_agents: int, params: FilterParams, dtype) -> tuple[Array, Array]:
    upper = jnp.full((n_agents, 2), params.u_max, dtype)
    return -upper, upper


def build_qp(
    inputs: FilterInputs,
    params: FilterParams,
    pairs: tuple[Int[Array, "S"], Int[Array, "S"]] | None = None,
) -> tuple[FilterQP, Bool[Array, "N"]]:
    """Assemble the structured QP of one scene (weights normalised by ``W``, module docstring); also returns
    which gammas were clipped into ``params.gamma_range``. ``inputs.offsets``: disc centres per agent
    (``pair_rows``). ``inputs.paths``, ``path_mask``: the agents' paths ahead, used by the ``conflict_point`` kind
    (``resp_env.cbf.pair_rows``), which also gets the weights to choose the order at crossings. ``pairs``: run-time
    row slots (pruned rows, ``resp_env.pruning``); default all pairs."""
    u_des, states, gamma, present, radii = inputs.u_des, inputs.states, inputs.gamma, inputs.present, inputs.radii
    lower, upper = inputs.lower, inputs.upper
    n_agents = states.shape[0]
    dtype = states.dtype
    if lower is None or upper is None:
        lower, upper = default_bounds(n_agents, params, dtype)
    floor, ceiling = params.gamma_range
    clamped = present & ((gamma < floor) | (gamma > ceiling))
    gamma_eff = jnp.clip(gamma, floor, ceiling)
    weight = gamma_eff + params.beta1
    scale = jnp.max(jnp.where(present, weight, 0.0), initial=0.0)
    scale = jnp.where(scale > 0, scale, 1.0)
    u_des = jnp.where(present[:, None], u_des, 0.0)
    # Absent agents get a box that always contains 0, so they are feasible and inert.
    lower = jnp.where(present[:, None], lower, -1.0).astype(dtype)
    upper = jnp.where(present[:, None], upper, 1.0).astype(dtype)
    hess_u = jnp.repeat(jnp.where(present, 2.0 * weight / scale, 2.0), 2)
    hess = jnp.concatenate([hess_u, jnp.full((1,), 2.0 * params.beta2, dtype)])
    # The linear term of (gamma |u - udes|^2 + beta1 |u - r|^2) / W, r the objective's reference (module docstring).
    lin_u = (-2.0 * jnp.where(present[:, None], _pull(u_des, states, gamma_eff, params) / scale, 0.0)).reshape(-1)
    lin = jnp.concatenate([lin_u, jnp.zeros((1,), dtype)])
    rows = pair_rows(states, radii, present, params.cbf, inputs.offsets, paths=inputs.paths, path_mask=inputs.path_mask,
                     weights=weight, pairs=pairs)
    return FilterQP(hess_diag=hess.astype(dtype), linear=lin.astype(dtype), rows=rows, lower=lower, upper=upper), clamped


def dense_inequalities(qp: FilterQP) -> tuple[Array, Array]:
    """All inequalities as ``A x <= c`` (qpax/OSQP form): pair rows, upper box, lower box, ``-eps <= 0``.

    Shapes: ``A (P + 4N + 1, 2N + 1)``, ``c (P + 4N + 1,)``.
    """
    n = qp.hess_diag.shape[-1]
    n_u = n - 1
    g = dense_constraint_matrix(qp.rows, qp.lower.shape[-2])  # (P, 2N)
    n_pairs = g.shape[0]
    dtype = qp.hess_diag.dtype
    pair_a = -jnp.concatenate([g, jnp.ones((n_pairs, 1), dtype)], axis=1)
    eye = jnp.eye(n_u, n, dtype=dtype)
    eps_row = jnp.zeros((1, n), dtype).at[0, -1].set(-1.0)
    a = jnp.concatenate([pair_a, eye, -eye, eps_row], axis=0)
    c = jnp.concatenate([qp.rows.h, qp.upper.reshape(-1), -qp.lower.reshape(-1), jnp.zeros((1,), dtype)])
    return a, c


def _solve_qpax(qp: FilterQP, params: FilterParams) -> tuple[Array, Array, Array, Array]:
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
    return x, z, iters, jnp.zeros((), bool)


def solve(qp: FilterQP, params: FilterParams) -> tuple[Array, Array, Array, Array]:
    """Solve one structured QP; returns primal ``x (n,)``, duals ``(m,)`` (dense ordering), iterations and
    ``resolved ()`` (the structured solver re-solved it, see ``resp_env.structured_qp``)."""
    if params.solver == "qpax":
        return _solve_qpax(qp, params)
    if params.solver == "structured":
        return solve_structured(qp, params)
    raise ValueError(f"unknown filter solver {params.solver!r}; choose one of {', '.join(SOLVERS)}")


def _check_solver(params: FilterParams) -> None:
    if params.solver not in SOLVERS:
        raise ValueError(f"unknown filter solver {params.solver!r}; choose one of {', '.join(SOLVERS)}")


def pair_values(qp: FilterQP, u: Float[Array, "N 2"]) -> Float[Array, "P"]:
    """``G u + h`` row by row (``>= -eps`` is the constraint; ``resp_env.cbf.pair_condition``)."""
    return pair_condition(qp.rows, u)


def binding_pairs(
    inputs: FilterInputs,
    params: FilterParams = FilterParams(),
    tolerance: float = 1e-6,
    at: Float[Array, "N 2"] | None = None,
) -> Bool[Array, "P"]:
    """Which of the C(N,2) pair rows bind: the rows the filter itself builds from these inputs (``build_qp``,
    the filter's own inputs, paths and weights included, so the ``conflict_point`` kind gets its crossing rows
    and its order), violated by more than ``tolerance`` at the unconstrained optimum
    ``clip(unconstrained_optimum(...))`` (the solution where no row binds), or at the controls ``at (N, 2)``
    (e.g. recorded ones). The one place outside the filter
    that tells whether gamma can change what a pair does (``training.counterfactual.outcomes.pair_row_binds``,
    the data statistics). Where a single row binds it is exactly the filter's active row
    (``FilterDiagnostics.active_pairs``; tests/test_filter_basics.py)."""
    qp, _ = build_qp(inputs, params)
    if at is None:
        at = jnp.clip(-qp.linear[:-1] / qp.hess_diag[:-1], qp.lower.reshape(-1), qp.upper.reshape(-1)).reshape(-1, 2)
    return qp.rows.present & (pair_values(qp, at) < -tolerance)


def safe_fallback_control(qp: FilterQP, u_des: Float[Array, "N 2"], present: Bool[Array, "N"]) -> Float[Array, "N 2"]:
    """The fallback for a scene whose solve failed (module docstring), always finite for finite boxes.

    ``u_c = clip(u_des)`` when it satisfies every present CBF row. Otherwise, with ``omega_p`` the violation of
    row p at ``u_c``, agent k takes the box corner that maximises ``sum_p omega_p (c_i . u_i + c_j . u_j)`` over
    its box, i.e. it is pushed along its own coefficients: per component the upper bound where
    ``d_k = sum_{p: i_p = k} omega_p c_i[p] + sum_{p: j_p = k} omega_p c_j[p]`` is positive, the lower where it is
    negative, and ``clip(0)`` where it is 0 (agents in no violated pair, or with a zero coefficient in all of
    theirs). Non-finite inputs count as 0.
    """
    n_agents = u_des.shape[0]
    lower = jnp.nan_to_num(qp.lower, nan=0.0)
    upper = jnp.maximum(jnp.nan_to_num(qp.upper, nan=0.0), lower)
    u_clip = jnp.clip(jnp.where(jnp.isfinite(u_des), u_des, 0.0), lower, upper)
    u_clip = jnp.where(present[:, None], u_clip, 0.0)
    if n_agents < 2:
        return u_clip
    rows = qp.rows
    values = pair_values(qp, u_clip)
    violation = jnp.where(rows.present & jnp.isfinite(values), jnp.maximum(-values, 0.0), 0.0)
    push = jnp.stack([jnp.where(jnp.isfinite(c), c, 0.0) for c in (rows.coef_i, rows.coef_j)]) * violation[:, None]
    # Incidence matmul, not a scatter: this runs for every scene (selected by where), and XLA's scatter is slow.
    ii, jj = rows.agents(n_agents)
    direction = jnp.einsum("spn,spc->nc", pair_incidence_of(ii, jj, n_agents, u_des.dtype), push)
    coast = jnp.clip(jnp.zeros_like(u_clip), lower, upper)
    brake = jnp.where(direction > 0, upper, jnp.where(direction < 0, lower, coast))
    brake = jnp.where(present[:, None], brake, 0.0)
    return jnp.where(jnp.any(violation > 0), brake, u_clip)


class _PrunedReport(eqx.Module):
    """What the pruned filter adds to a scene's diagnostics: the rows of every pair (``full_rows``, the check's
    rows: ``resp_env.pruning``), whether the first solution violated a pruned pair (``violation``) and whether
    one is still violated after the re-solve (``unresolved``: the scene counts as unconverged)."""

    full_rows: PairRows
    violation: Array
    unresolved: Array


def _diagnostics(qp, clamped, x, duals, iters, resolved, params, fallback, inputs_finite,
                 pruned: _PrunedReport | None = None) -> FilterDiagnostics:
    n_agents = qp.lower.shape[0]
    rows = qp.rows
    x_ng = jax.lax.stop_gradient(x)
    u_ng = x_ng[: 2 * n_agents].reshape(n_agents, 2)
    active = rows.present & (pair_values(jax.lax.stop_gradient(qp), u_ng) + x_ng[-1] <= 1e-3)
    residual, relative = structured_kkt_residual(jax.lax.stop_gradient(qp), x_ng, jax.lax.stop_gradient(duals))
    tol = default_tolerance(x.dtype) if params.tol is None else params.tol
    # A scene with non-finite inputs was solved on a sanitised copy: its residuals say nothing about its input.
    residual = jnp.where(inputs_finite, residual, jnp.inf)
    relative = jnp.where(inputs_finite, relative, jnp.inf)
    converged = relative <= tol
    violation = jnp.zeros((), bool)
    if pruned is not None:  # report over all C(N,2) pairs; a pruned row still violated is not a converged solve
        active = pruning.to_full(active, rows.pair_i, rows.pair_j, rows.present, n_agents)
        rows = pruned.full_rows
        converged = converged & ~pruned.unresolved
        violation = pruned.violation
    big = jnp.asarray(NO_PAIR_VALUE, x.dtype)
    return FilterDiagnostics(
        iterations=jnp.asarray(iters, jnp.int32),
        converged=converged,
        kkt_residual=residual,
        relative_residual=relative,
        resolved=jnp.asarray(resolved, bool),
        fallback=fallback & ~converged,
        active_pairs=active,
        min_b=jnp.min(jnp.where(rows.present, rows.b, big), initial=NO_PAIR_VALUE),
        min_distance=jnp.min(jnp.where(rows.present, rows.distance, big), initial=NO_PAIR_VALUE),
        gamma_clamped=clamped,
        pruned_violation=violation,
    )


def _result(
    qp: FilterQP, clamped: Array, x: Array, duals: Array, iters: Array, resolved: Array, present: Array,
    u_des: Array, params: FilterParams, inputs_finite: Array, pruned: _PrunedReport | None = None,
) -> FilterResult:
    """Controls, slack and diagnostics of one solved scene (the safe fallback where it did not converge).

    The fallback carries no gradient (``stop_gradient``): a scene that falls back contributes exactly zero
    gradient to every input, and a scene with non-finite inputs (solved on its sanitised copy, see
    ``responsibility_filter``) leaves the gradients of the other scenes of a batch finite."""
    diagnostics = _diagnostics(qp, clamped, x, duals, iters, resolved, params, jnp.asarray(params.safe_fallback),
                               inputs_finite, pruned)
    if pruned is not None:  # the fallback guards every pair, not only the kept ones
        qp = eqx.tree_at(lambda q: q.rows, qp, pruned.full_rows)
    n_agents = present.shape[0]
    u = x[: 2 * n_agents].reshape(n_agents, 2)
    u = jnp.where(present[:, None], u, 0.0)
    slack = x[-1]
    if params.safe_fallback:
        qp_ng, u_des_ng = jax.lax.stop_gradient((qp, u_des))
        u_safe = safe_fallback_control(qp_ng, u_des_ng, present)
        slack_safe = jnp.maximum(-jnp.min(jnp.where(qp_ng.rows.present, pair_values(qp_ng, u_safe), jnp.inf),
                                          initial=jnp.inf), 0.0) if n_agents > 1 else jnp.zeros((), x.dtype)
        u = jnp.where(diagnostics.fallback, u_safe, u)
        slack = jnp.where(diagnostics.fallback, jnp.nan_to_num(slack_safe, posinf=0.0), slack)
    return FilterResult(u=u, slack=slack, diagnostics=diagnostics)


def _unconstrained(qp: FilterQP, clamped: Array, present: Array, u_des: Array, params: FilterParams,
                   inputs_finite: Array) -> FilterResult:
    """Exact solution without pair rows (N = 1): the unconstrained optimum clipped into the box, eps = 0."""
    u = jnp.clip(-qp.linear[:-1] / qp.hess_diag[:-1], qp.lower.reshape(-1), qp.upper.reshape(-1))
    x = jnp.concatenate([u, jnp.zeros((1,), u.dtype)])
    # Box multipliers from stationarity (H u + f + z_up - z_lo = 0).
    push = qp.hess_diag[:-1] * u + qp.linear[:-1]
    duals = jnp.concatenate([jnp.maximum(-push, 0.0), jnp.maximum(push, 0.0), jnp.zeros((1,), u.dtype)])
    return _result(qp, clamped, x, duals, jnp.zeros((), jnp.int32), jnp.zeros((), bool), present, u_des, params,
                   inputs_finite)


def responsibility_filter(
    u_des: Float[Array, "N 2"],
    states: Float[Array, "N 4"],
    gamma: Float[Array, "N"],
    present: Bool[Array, "N"],
    radii: Float[Array, "N"],
    params: FilterParams = FilterParams(),
    lower: Float[Array, "N 2"] | None = None,
    upper: Float[Array, "N 2"] | None = None,
    offsets: Float[Array, "N K 2"] | None = None,
    paths: Float[Array, "N W 2"] | None = None,
    path_mask: Bool[Array, "N W"] | None = None,
) -> FilterResult:
    """Project the desired controls of one scene onto the safe set: ``proj(u_des; x, gamma)``.

    Shapes: ``u_des (N, 2)``, ``states (N, 4)`` rows ``[px, py, vx, vy]``, ``gamma (N,)``, ``present (N,)``,
    ``radii (N,)`` (disc radius per agent, m), optional per-agent boxes ``lower, upper (N, 2)``, optional
    ``offsets (N, K, 2)``: K disc centres per agent relative to its centre (world frame, ``resp_env.geometry``);
    each pair's row is then taken between its closest discs (``resp_env.cbf.pair_rows``) and ``radii`` is each
    disc's radius. Optional paths ahead ``paths (N, W, 2)`` with ``path_mask (N, W)`` (the ``conflict_point``
    kind's; ignored by the others): the fields of ``FilterInputs``, which ``filter_scene`` takes whole. For a batch
    of scenes use ``batched_filter`` or ``jax.vmap`` (the same computation).
    """
    return filter_scene(FilterInputs(u_des, states, gamma, present, radii, lower, upper, offsets, paths, path_mask),
                        params)


# Jitted so that an eager call (a user's first call, a script, a test) is one XLA program, not the hundreds of
# small op-by-op ones the solver's loops and conditionals make outside a trace; inside a caller's jit, vmap or
# grad the trace is simply inlined. ``params`` has no array leaves (every field is static), so it is part of the
# cache key.
@jax.jit
def filter_scene(inputs: FilterInputs, params: FilterParams = FilterParams()) -> FilterResult:
    """``responsibility_filter`` on one scene's ``FilterInputs`` (``jax.vmap`` it over a batch)."""
    _check_solver(params)
    inputs_finite, agent_finite, inputs = inputs.sanitised()
    present, u_des = inputs.present, inputs.u_des
    qp, clamped = build_qp(inputs, params)
    if inputs.n_agents < 2:
        return _unconstrained(qp, clamped, present, u_des, params, inputs_finite)
    if pruning.prunes(inputs.n_agents, params.neighbours):
        return _pruned_filter(params, inputs_finite, agent_finite, inputs)
    # Pairs touching an agent with non-finite inputs are ignored by the fallback and the distance diagnostics.
    ii, jj = pair_indices(inputs.n_agents)
    qp = eqx.tree_at(lambda q: q.rows.present, qp, qp.rows.present & agent_finite[ii] & agent_finite[jj])
    x, duals, iters, resolved = solve(qp, params)
    return _result(qp, clamped, x, duals, iters, resolved, present, u_des, params, inputs_finite)


# A pruned pair counts as violated below -tol (1 + |h|): a few units of the solve's own accuracy.
_PRUNED_TOL = {jnp.dtype(jnp.float32): 1e-4, jnp.dtype(jnp.float64): 1e-7}
# Re-solves after the first pruned solve, each with every pair violated so far given a slot.
PRUNED_REPAIRS = 3


def _slots(params: FilterParams, priority, agent_finite, states, present, radii, offsets):
    """``(pair_i, pair_j, used)`` row slots of a scene (``resp_env.pruning``; pairs in ``priority (N, N)`` first)."""
    gap = pruning.approach_gaps(states, radii, present & agent_finite, params.neighbour_horizon, params.cbf.margin,
                                offsets)
    return pruning.neighbour_slots(jax.lax.stop_gradient(jnp.where(priority, -jnp.inf, gap)), params.neighbours)


def _solve_on_slots(params: FilterParams, slots, inputs: FilterInputs):
    """Build and solve the QP on the row slots ``(pair_i, pair_j, keep)``: ``(qp, clamped, x, duals, iterations,
    resolved)``."""
    pair_i, pair_j, keep = slots
    qp, clamped = build_qp(inputs, params, pairs=(pair_i, pair_j))
    rows = inert_absent(dataclasses.replace(qp.rows, present=qp.rows.present & keep), params.cbf.inert_h)
    qp = eqx.tree_at(lambda q: q.rows, qp, rows)
    return (qp, clamped, *solve(qp, params))


def _pruned_violations(full_rows: PairRows, qp: FilterQP, x: Array) -> Array:
    """``(P,)``: present pairs without a slot in ``qp`` whose row ``x`` violates (``_PRUNED_TOL``)."""
    n_agents = qp.lower.shape[0]
    x = jax.lax.stop_gradient(x)
    u = x[: 2 * n_agents].reshape(n_agents, 2)
    kept = pruning.kept_pairs(qp.rows.pair_i, qp.rows.pair_j, qp.rows.present, n_agents)
    values = pair_condition(full_rows, u) + x[-1]
    tol = _PRUNED_TOL[jnp.dtype(x.dtype)] * (1.0 + jnp.abs(full_rows.h))
    return full_rows.present & ~kept & (values < -tol)


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _with_slot_gradient(params, x, slots, *inputs):
    """``x`` (the solution found by the repair loop, computed without gradients) with the gradient of the QP on
    its final ``slots``: the backward pass solves that QP again and differentiates it (``_solve_on_slots``).
    ``inputs``: ``FilterInputs.fields()`` (a flat tuple, so integer and boolean fields can take ``None``)."""
    return x


def _slot_gradient_fwd(params, x, slots, *inputs):
    return x, (slots, inputs)


def _slot_gradient_bwd(params, residuals, x_bar):
    slots, inputs = residuals
    _, pullback = jax.vjp(lambda *a: _solve_on_slots(params, slots, FilterInputs(*a))[2], *inputs)
    cotangents = pullback(x_bar)
    # Integer and boolean inputs (the presence and path masks) take no cotangent.
    cotangents = tuple(None if a is None or not jnp.issubdtype(a.dtype, jnp.floating) else c
                       for a, c in zip(inputs, cotangents))
    return (None, None, *cotangents)


_with_slot_gradient.defvjp(_slot_gradient_fwd, _slot_gradient_bwd)


def _pruned_filter(params, inputs_finite, agent_finite, inputs: FilterInputs) -> FilterResult:
    """The filter on ``params.neighbours`` rows per agent, checked against every pair (``resp_env.pruning``).

    A ``lax.while_loop`` solves on the nearest-neighbour slots, checks the pruned pairs at the solution and, while
    one is violated (at most ``PRUNED_REPAIRS`` times), solves again with every pair violated so far ranked
    first. Under ``vmap`` the loop runs another round only while some scene of the batch needs one. The loop
    runs without gradients; ``_with_slot_gradient`` gives the solution the gradient of the QP on its final slots."""
    n_agents = inputs.n_agents
    ii, jj = pair_indices(n_agents)
    # The check's rows: every pair, without paths (the conflict_point kind's braking backstop).
    full_rows = jax.lax.stop_gradient(pair_rows(inputs.states, inputs.radii, inputs.present, params.cbf,
                                                inputs.offsets))
    full_rows = inert_absent(dataclasses.replace(full_rows, present=full_rows.present & agent_finite[ii]
                                                 & agent_finite[jj]), params.cbf.inert_h)
    frozen = jax.lax.stop_gradient(inputs)

    def solve_round(priority):
        slots = _slots(params, priority, agent_finite, frozen.states, frozen.present, frozen.radii, frozen.offsets)
        out = _solve_on_slots(params, slots, frozen)
        return out, _pruned_violations(full_rows, out[0], out[2])

    def cond(carry):
        rounds, _, _, violated, _ = carry
        return (rounds == 0) | (jnp.any(violated) & (rounds <= PRUNED_REPAIRS))

    def body(carry):
        rounds, priority, _, violated, first_violation = carry
        priority = priority | pruning.priority_matrix(violated, n_agents)
        out, violated = solve_round(priority)
        first_violation = jnp.where(rounds == 0, jnp.any(violated), first_violation)
        return rounds + 1, priority, out, violated, first_violation

    no_priority = jnp.zeros((n_agents, n_agents), bool)
    shapes = jax.eval_shape(solve_round, no_priority)
    before_first = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)  # round 0 overwrites it
    start = (jnp.zeros((), jnp.int32), no_priority, before_first[0], before_first[1], jnp.zeros((), bool))
    _, _, out, violated, first_violation = jax.lax.while_loop(cond, body, start)
    qp, clamped, x, duals, iters, resolved = out
    slots = (qp.rows.pair_i, qp.rows.pair_j, qp.rows.present)
    x = _with_slot_gradient(params, x, slots, *inputs.fields())
    report = _PrunedReport(full_rows=full_rows, violation=first_violation, unresolved=jnp.any(violated))
    return _result(qp, clamped, x, duals, iters, resolved, inputs.present, inputs.u_des, params, inputs_finite,
                   report)


def batched_filter(
    u_des: Float[Array, "B N 2"],
    states: Float[Array, "B N 4"],
    gamma: Float[Array, "B N"],
    present: Bool[Array, "B N"],
    radii: Float[Array, "B N"],
    params: FilterParams = FilterParams(),
    lower: Float[Array, "B N 2"] | None = None,
    upper: Float[Array, "B N 2"] | None = None,
    offsets: Float[Array, "B N K 2"] | None = None,
    paths: Float[Array, "B N W 2"] | None = None,
    path_mask: Bool[Array, "B N W"] | None = None,
) -> FilterResult:
    """``responsibility_filter`` over a leading batch axis of scenes (every output gains a leading ``B``).

    It is a plain ``jax.vmap``: under vmap the structured solver folds the mapped axis into its batch-last kernel
    (``structured_qp``'s ``custom_vmap``), so nested or outer vmaps (e.g. over environments) run it too.
    """
    inputs = FilterInputs(u_des, states, gamma, present, radii, lower, upper, offsets, paths, path_mask)
    return jax.vmap(filter_scene, in_axes=(0, None))(inputs, params)
