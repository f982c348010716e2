"""An independent float64 reference for the filter QP, and the scene generators of the property suite.

The reference rebuilds the dense problem from ``build_qp`` (whose rows ``tests/test_cbf.py`` checks against the
formulas), or takes a ``FilterQP`` with any rows (``reference_qp_solution``: coupled rows ``c_i.u_i + c_j.u_j``,
its dense form built here in NumPy), and solves it with Clarabel at the tightest of 1e-12 / 1e-10 / 1e-8 that it
reports solved, then
polishes it on active sets guessed from Clarabel's point (exact equality-constrained KKT solves, kept only if
feasible with non-negative multipliers; the lowest objective of those wins).
"""

import clarabel
import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp

from resp_env.filter import FilterInputs, FilterParams, build_qp


def _polish_on(hess, lin, a, c, active):
    a_act = a[active]
    n, k = hess.shape[0], a_act.shape[0]
    kkt = np.block([[np.diag(hess), a_act.T], [a_act, np.zeros((k, k))]])
    sol = np.linalg.lstsq(kkt, np.concatenate([-lin, c[active]]), rcond=None)[0]
    x_p, multipliers = sol[:n], sol[n:]
    feasible = np.all(c - a @ x_p >= -1e-9 * (1.0 + np.abs(c))) and np.all(multipliers >= -1e-9)
    return x_p if feasible else None


def _polish(hess, lin, a, c, x):
    """The exact KKT point of the best active set guessed from Clarabel's point: rows with relative gap below
    1e-7, 1e-5, 1e-3 or 1e-2 (Clarabel's point can leave weakly bound rows, multipliers ~1e-4 beside ~1e5,
    1e-2 from tight: its objective is then off by 1e-11 relative, its controls by 0.2). Among the guesses that
    are primal and dual feasible, the lowest objective; Clarabel's point if none is."""
    objective = lambda v: 0.5 * v @ (hess * v) + lin @ v  # noqa: E731
    gap = c - a @ x
    best = x
    for threshold in (1e-7, 1e-5, 1e-3, 1e-2):
        x_p = _polish_on(hess, lin, a, c, gap < threshold * (1.0 + np.abs(c)))
        if x_p is not None and (best is x or objective(x_p) < objective(best)):
            best = x_p
    return best


def reference_solution(u_des, states, gamma, present, radii, params=FilterParams(), lower=None, upper=None):
    """``(u (N, 2), slack)`` of one scene in float64, or ``None`` when Clarabel finds the QP infeasible."""
    with jax.enable_x64(True):
        f64 = lambda v: None if v is None else jnp.asarray(np.asarray(v, np.float64))  # noqa: E731
        qp, _ = build_qp(FilterInputs(f64(u_des), f64(states), f64(gamma), jnp.asarray(present), f64(radii),
                                      f64(lower), f64(upper)), params)
    return reference_qp_solution(qp)


def dense_problem(qp):
    """``A x <= c`` of one ``FilterQP`` built here in NumPy from the row coefficients (independent of
    ``resp_env.filter.dense_inequalities``): pair rows ``-(c_i.u_i + c_j.u_j + eps) <= h``, the box, ``-eps <= 0``."""
    coef_i, coef_j = (np.asarray(v, np.float64) for v in (qp.rows.coef_i, qp.rows.coef_j))
    n_agents = qp.lower.shape[0]
    n = 2 * n_agents + 1
    pairs = list(zip(*np.triu_indices(n_agents, k=1)))
    a = np.zeros((len(pairs) + 4 * n_agents + 1, n))
    for p, (i, j) in enumerate(pairs):
        a[p, 2 * i : 2 * i + 2] = -coef_i[p]
        a[p, 2 * j : 2 * j + 2] = -coef_j[p]
        a[p, -1] = -1.0
    a[len(pairs) : len(pairs) + 2 * n_agents, : 2 * n_agents] = np.eye(2 * n_agents)
    a[len(pairs) + 2 * n_agents : -1, : 2 * n_agents] = -np.eye(2 * n_agents)
    a[-1, -1] = -1.0
    c = np.concatenate([np.asarray(qp.rows.h, np.float64), np.asarray(qp.upper, np.float64).reshape(-1),
                        -np.asarray(qp.lower, np.float64).reshape(-1), [0.0]])
    return a, c


def reference_qp_solution(qp):
    """``(u (N, 2), slack)`` of one ``FilterQP`` (any rows, e.g. coupled ones) in float64, or ``None`` when
    Clarabel finds it infeasible. The dense problem is ``resp_env.filter.dense_inequalities``."""
    a, c = dense_problem(qp)
    hess, lin = np.asarray(qp.hess_diag, np.float64), np.asarray(qp.linear, np.float64)
    # The tightest tolerance Clarabel reaches: at 1e-12 it sometimes stops with InsufficientProgress at a point
    # worse than ours by 1e-3 in the objective, so step down until it reports Solved.
    for tol in (1e-12, 1e-10, 1e-8):
        settings = clarabel.DefaultSettings()
        settings.verbose = False
        settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
        settings.max_iter = 500
        solver = clarabel.DefaultSolver(sp.csc_matrix(np.diag(hess)), lin, sp.csc_matrix(a), c,
                                        [clarabel.NonnegativeConeT(a.shape[0])], settings)
        solution = solver.solve()
        status = str(solution.status)
        if "Infeasible" in status:
            return None
        if status.endswith("Solved") and "Almost" not in status:
            break
    else:
        raise RuntimeError(f"Clarabel did not solve the reference QP: {status}")
    x = _polish(hess, lin, a, c, np.asarray(solution.x))
    n = qp.lower.shape[0]
    return x[: 2 * n].reshape(n, 2), float(x[-1])


def hard_scene(rng, n_agents, n_slots):
    """The issue's hard distribution: converging agents, gamma log-uniform in [1e-2, 1e2], radii 0.1-0.6,
    padded to ``n_slots`` with absent agents. Returns ``(u_des, states, gamma, present, radii)``."""
    spread = 1.5 * np.sqrt(n_agents)
    pos, vel = np.zeros((n_slots, 2)), np.zeros((n_slots, 2))
    u_des, gamma, radii = np.zeros((n_slots, 2)), np.ones(n_slots), np.full(n_slots, 0.3)
    pos[:n_agents] = rng.uniform(-spread, spread, (n_agents, 2))
    vel[:n_agents] = -0.5 * pos[:n_agents] + rng.normal(0.0, 0.5, (n_agents, 2))
    u_des[:n_agents] = rng.normal(0.0, 1.5, (n_agents, 2))
    gamma[:n_agents] = np.exp(rng.uniform(np.log(1e-2), np.log(1e2), n_agents))
    radii[:n_agents] = rng.uniform(0.1, 0.6, n_agents)
    return u_des, np.concatenate([pos, vel], -1), gamma, np.arange(n_slots) < n_agents, radii


def stack(scenes, dtype):
    parts = [np.stack(p) for p in zip(*scenes)]
    return [jnp.asarray(p) if p.dtype == bool else jnp.asarray(p, dtype) for p in parts]
