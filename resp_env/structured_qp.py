"""Structure-exploiting primal-dual interior point for the responsibility filter QP (``FilterQP``).

Problem (one scene, ``n = 2N + 1`` variables ``x = [u_1x, u_1y, ..., u_Nx, u_Ny, eps]``, ``P = C(N, 2)`` pairs):

    min 0.5 x' diag(hess_diag) x + linear' x
    s.t. A x <= c   with rows, in the ``dense_inequalities`` order,
         pairs  -(n_p.(u_i - u_j) + eps) <= h_p       (P rows, 5 nonzeros each)
         upper   u <= upper                           (2N rows)
         lower  -u <= -lower                          (2N rows)
         slack  -eps <= 0                             (1 row)

Method: Mehrotra predictor-corrector with a fixed iteration count (no data-dependent control flow, so a batch
runs in lockstep). Each iteration eliminates slacks and multipliers and factors the reduced ``n x n`` matrix

    K = diag(hess_diag + box weights) + sum_p w_p a_p a_p'      (w = z / s, a_p the pair row)

which is assembled directly from per-pair 2x2 blocks (no dense ``A``), and factors it by a Cholesky unrolled over
columns and vectorised across the batch. Arrays are laid out batch-last, ``(..., B)``, so every operation is a
wide elementwise loop over scenes; small constant incidence matrices replace scatters.

float32 safeguards: the barrier weights ``z / s`` are clamped to ``[0, w_max]`` (``1e6`` in float32, ``1e12`` in
float64) and each Cholesky pivot is floored at its Hessian diagonal entry, which is a proven lower bound
(``K >= diag(hess_diag)``), so the factor never sees a zero or negative pivot from round-off. Each scene returns
the iterate with the smallest KKT merit ``max(|r_dual|, |r_primal|, max s z)`` visited: once a slack reaches the
float32 floor while its multiplier is large, the clamped weight makes the Newton step inconsistent and a
converged scene could jump away again (that, not slow convergence, was the 0.04-0.3 worst-case float32 residual
at batch 1024; more iterations made it worse).

Iterations (``FilterParams.iterations`` overrides): 10 in float32, 20 in float64. Supported accuracy, measured
on 1024 random scenes per N with several binding pairs (``bench/filter.py``, ``tests/test_filter.py``):
float64 KKT residual below 1e-6 (typically 1e-11) and agreement with OSQP to 1e-5 (tested); float32 KKT
residual at most 1e-3 (measured max 2.6e-4 at N = 6, 5e-4 at N = 12; p99 7e-5 / 2e-4), controls within 2e-2
m/s^2 of the float64 solution (measured max 2.5e-3 at N = 6, 1.3e-2 at N = 12 in near-degenerate scenes; p99
8e-4 / 7e-3), tested at 2e-2 against OSQP.

Gradients: ``jax.custom_vjp`` differentiates the KKT conditions implicitly at the returned point, never through
the unrolled loop. Gradients reach ``hess_diag, linear, rows.normal, rows.h, lower, upper`` (hence gamma, u_des
and the states through ``build_qp``). The adjoint treats the active set of the solution (rows with ``z > s``) as
equalities and solves ``[[H, A_a'], [A_a, 0]]`` exactly: a regularised factor ``H + w A_a' A_a`` with moderate
``w`` (1e8 float64, 1e4 float32) preconditions a few steps of iterative refinement. (A single solve with
``w = 1e12`` was ill-conditioned enough to leave ~1e-4 relative gradient errors in float64.) Away from
active-set switches the gradient matches the closed form to 1e-8 and central differences to 1e-5 (tested); at
a switch it is one of the two one-sided values (finite and bounded).
"""

from __future__ import annotations

from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from resp_env.cbf import PairRows

ITERATIONS_FLOAT32 = 10
ITERATIONS_FLOAT64 = 20
_W_MAX = {np.dtype(np.float32): 1e6, np.dtype(np.float64): 1e12}
_TINY = {np.dtype(np.float32): 1e-20, np.dtype(np.float64): 1e-200}
_STEP_FRACTION = 0.99
# Adjoint: active rows are equalities, imposed by a regularised (penalty) factor of moderate weight plus iterative
# refinement on the exact equality-constrained system. A huge penalty (1e12) instead would make K so ill-conditioned
# that float64 round-off alone gave ~1e-4 relative gradient errors. Each refinement step contracts the error by
# about max(|A H^-1 A'| / w, cond(K) eps_mach): ~1e-6 (float64), ~1e-2 (float32).
_W_ADJOINT = {np.dtype(np.float32): 1e4, np.dtype(np.float64): 1e8}
_ADJOINT_REFINEMENTS = 3


def default_iterations(dtype) -> int:
    """Fixed iteration count for a dtype (float32: 10, float64: 20)."""
    return ITERATIONS_FLOAT64 if jnp.dtype(dtype) == jnp.float64 else ITERATIONS_FLOAT32


def _pair_start(n_agents: int, i: int) -> int:
    """Pairs run (0,1), (0,2), ..., (0,N-1), (1,2), ...: agent i's pairs with later agents start here."""
    return i * n_agents - i * (i + 1) // 2


def _pair_index(n_agents: int, i: int, k: int) -> int:
    return _pair_start(n_agents, i) + (k - i - 1)


class _Problem(NamedTuple):
    """One batch of QPs, batch-last: ``hd, f (n, B)``, ``normal (P, 2, B)``, ``c (m, B)`` (dense order)."""

    hd: jax.Array
    f: jax.Array
    normal: jax.Array
    c: jax.Array


class _Factor(NamedTuple):
    """Cholesky factor of K by columns: ``diag[j] (B,)`` and ``sub[j] (n - j - 1, B)`` (rows below j)."""

    diag: tuple
    sub: tuple


class _Residuals(NamedTuple):
    """What the backward pass needs: the problem, the solution, barrier weights and the stored factor."""

    prob: _Problem
    x: jax.Array
    z: jax.Array
    w: jax.Array
    factor: _Factor


def _sizes(prob: _Problem) -> tuple[int, int]:
    n_pairs = prob.normal.shape[0]
    n_agents = (prob.hd.shape[0] - 1) // 2
    return n_agents, n_pairs


def _pair_difference(v_u: jax.Array) -> jax.Array:
    """``v_i - v_j`` for every pair, ``v_u (N, ..., B) -> (P, ..., B)`` (static slices, one fused loop)."""
    n_agents = v_u.shape[0]
    return jnp.concatenate([v_u[i : i + 1] - v_u[i + 1 :] for i in range(n_agents - 1)], axis=0)


def _pair_scatter(values: jax.Array, n_agents: int, sign: float) -> jax.Array:
    """``out_k = sum_{pairs (k, l)} v_p + sign * sum_{pairs (i, k)} v_p``: ``(P, ..., B) -> (N, ..., B)``."""
    out = []
    for k in range(n_agents):
        start = _pair_start(n_agents, k)
        total = jnp.sum(values[start : start + n_agents - 1 - k], axis=0)
        for i in range(k):
            total = total + sign * values[_pair_index(n_agents, i, k)]
        out.append(total)
    return jnp.stack(out, axis=0)


def _split(prob: _Problem, t: jax.Array):
    n_agents, n_pairs = _sizes(prob)
    n_u = 2 * n_agents
    return t[:n_pairs], t[n_pairs : n_pairs + n_u], t[n_pairs + n_u : n_pairs + 2 * n_u], t[-1:]


def _apply_a(prob: _Problem, v: jax.Array) -> jax.Array:
    """``A v`` for ``v (n, B)`` -> ``(m, B)``."""
    n_agents, _ = _sizes(prob)
    v_e = v[-1:]
    diff = _pair_difference(v[:-1].reshape(n_agents, 2, -1))  # (P, 2, B)
    pair = -(jnp.sum(prob.normal * diff, axis=1) + v_e)
    return jnp.concatenate([pair, v[:-1], -v[:-1], -v_e], axis=0)


def _apply_at(prob: _Problem, t: jax.Array) -> jax.Array:
    """``A' t`` for ``t (m, B)`` -> ``(n, B)``."""
    n_agents, _ = _sizes(prob)
    t_pair, t_up, t_lo, t_eps = _split(prob, t)
    scatter = _pair_scatter(prob.normal * t_pair[:, None], n_agents, -1.0)  # (N, 2, B)
    u_part = -scatter.reshape(2 * n_agents, -1) + t_up - t_lo
    e_part = -jnp.sum(t_pair, axis=0, keepdims=True) - t_eps
    return jnp.concatenate([u_part, e_part], axis=0)


@lru_cache(maxsize=None)
def _entry_matrix(n_agents: int) -> np.ndarray:
    """``(n, n)`` static gather index: ``K[r, c] = table[index[r, c]]`` for the rows of ``_entry_table``.

    Table rows: ``-w n_x n_x, -w n_x n_y, -w n_y n_y`` per pair (3P), the same three of every agent's diagonal
    block (3N), the (eps, u) entries (2N), ``K[eps, eps]`` (1).
    """
    n_pairs = n_agents * (n_agents - 1) // 2
    n_u = 2 * n_agents
    diag0, eps0, ee = 3 * n_pairs, 3 * n_pairs + 3 * n_agents, 3 * n_pairs + 5 * n_agents
    entry = np.zeros((n_u + 1, n_u + 1), np.int32)
    sym = ((0, 1), (1, 2))  # component pair (a, b) -> which of xx, xy, yy
    for i in range(n_agents):
        for a in range(2):
            for b in range(2):
                entry[2 * i + a, 2 * i + b] = diag0 + 3 * i + sym[a][b]
                for k in range(i + 1, n_agents):
                    p = _pair_index(n_agents, i, k)
                    entry[2 * k + a, 2 * i + b] = entry[2 * i + b, 2 * k + a] = 3 * p + sym[a][b]
            entry[n_u, 2 * i + a] = entry[2 * i + a, n_u] = eps0 + 2 * i + a
    entry[n_u, n_u] = ee
    return entry


def _entry_table(prob: _Problem, w: jax.Array) -> jax.Array:
    """The distinct entries of ``K = H + A' diag(w) A`` as ``(3P + 5N + 1, B)`` (see ``_entry_matrix``)."""
    n_agents, _ = _sizes(prob)
    w_pair, w_up, w_lo, w_eps = _split(prob, w)
    nx, ny = prob.normal[:, 0], prob.normal[:, 1]
    wx, wy = w_pair * nx, w_pair * ny
    outer = jnp.stack([wx * nx, wx * ny, wy * ny], axis=1)  # (P, 3, B)
    box = (prob.hd[:-1] + w_up + w_lo).reshape(n_agents, 2, -1)
    agent = _pair_scatter(outer, n_agents, 1.0)
    agent = agent + jnp.stack([box[:, 0], jnp.zeros_like(box[:, 0]), box[:, 1]], axis=1)
    # Pair row a_p = -[n_p at i, -n_p at j, 1 at eps]: the (eps, u_i) entry is +w_p n_p, (eps, u_j) is -w_p n_p.
    eps_col = _pair_scatter(jnp.stack([wx, wy], axis=1), n_agents, -1.0)
    k_ee = prob.hd[-1:] + jnp.sum(w_pair, axis=0, keepdims=True) + w_eps
    batch = prob.hd.shape[-1]
    return jnp.concatenate(
        [-outer.reshape(-1, batch), agent.reshape(-1, batch), eps_col.reshape(-1, batch), k_ee], axis=0
    )


def _cholesky(table: jax.Array, pivot_floor: jax.Array) -> _Factor:
    """Right-looking Cholesky of K (given by its entry table), unrolled over columns and vectorised over the
    batch; each pivot is floored at ``pivot_floor (n, B)``. One rank-1 update of the dense trailing block per
    column keeps the traced graph O(n) ops (the left-looking form was O(n^2) and dominated compile time)."""
    n = pivot_floor.shape[0]
    trailing = table[_entry_matrix((n - 1) // 2)]  # (n, n, B)
    diag, sub = [], []
    for j in range(n):
        pivot = jnp.sqrt(jnp.maximum(trailing[0, 0], pivot_floor[j]))
        column = trailing[1:, 0] / pivot
        diag.append(pivot)
        sub.append(column)
        trailing = trailing[1:, 1:] - column[:, None] * column[None, :]
    return _Factor(tuple(diag), tuple(sub))


def _chol_solve(factor: _Factor, rhs: jax.Array) -> jax.Array:
    """Solve ``L L' x = rhs`` for ``rhs (n, B)`` (forward then backward substitution, O(n) traced ops)."""
    n = rhs.shape[0]
    ys = []
    rest = rhs
    for j in range(n):
        y_j = rest[0] / factor.diag[j]
        ys.append(y_j)
        rest = rest[1:] - factor.sub[j] * y_j
    tail = ((ys[-1] / factor.diag[-1]))[None]
    for j in range(n - 2, -1, -1):
        x_j = (ys[j] - jnp.sum(factor.sub[j] * tail, axis=0)) / factor.diag[j]
        tail = jnp.concatenate([x_j[None], tail], axis=0)
    return tail


def _max_step(v: jax.Array, dv: jax.Array) -> jax.Array:
    """Largest ``alpha <= 1`` keeping ``v + alpha dv >= 0`` (per scene)."""
    ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), 1.0)
    return jnp.minimum(jnp.min(ratio, axis=0), 1.0)


def _weights(s: jax.Array, z: jax.Array) -> jax.Array:
    w_max = _W_MAX[np.dtype(s.dtype)]
    return jnp.clip(z / s, 0.0, w_max)


def _initial_point(prob: _Problem) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Start at the unconstrained optimum clipped into the box (eps = 0), slacks ``max(c - A x, 1)``, unit
    multipliers: no factorisation needed, and the infeasible-start Newton steps absorb the rest."""
    _, up, lo, _ = _split(prob, prob.c)
    u0 = jnp.clip(-prob.f[:-1] / prob.hd[:-1], -lo, up)
    x = jnp.concatenate([u0, jnp.zeros_like(u0[:1])], axis=0)
    s = jnp.maximum(prob.c - _apply_a(prob, x), 1.0)
    z = jnp.ones_like(s)
    return x, s, z


def _iterate(prob: _Problem, n_iterations: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    tiny = _TINY[np.dtype(prob.hd.dtype)]
    m = prob.c.shape[0]

    def residuals(x, s, z):
        r_d = prob.hd * x + prob.f + _apply_at(prob, z)
        r_p = _apply_a(prob, x) + s - prob.c
        sz = s * z
        merit = jnp.maximum(jnp.max(jnp.abs(r_d), axis=0), jnp.max(jnp.maximum(jnp.abs(r_p), sz), axis=0))
        return r_d, r_p, sz, merit

    def keep_best(best, x, s, z, merit):
        """Per scene, the iterate with the smallest KKT merit so far. In float32 a scene whose slack reaches the
        round-off floor while its multiplier is large (clamped barrier weight) can take a bad step after it has
        converged; without this the returned point was up to 1e3x worse than the best one visited."""
        better = merit < best[3]
        pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
        return pick(x, best[0]), pick(s, best[1]), pick(z, best[2]), jnp.minimum(merit, best[3])

    def body(_, carry):
        x, s, z, best = carry
        w = _weights(s, z)
        factor = _cholesky(_entry_table(prob, w), prob.hd)
        r_d, r_p, sz, merit = residuals(x, s, z)
        best = keep_best(best, x, s, z, merit)
        mu = jnp.sum(sz, axis=0) / m

        def newton(_, state):
            # Pass 0 is the predictor (affine scaling, the carried ds, dz and sigma are 0); pass 1 the corrector
            # with centring sigma * mu and the second-order term of the predictor. One traced copy of the solve.
            _, _, ds_prev, dz_prev, sigma = state
            r_c = sz + ds_prev * dz_prev - sigma * mu
            rhs = -r_d - _apply_at(prob, w * r_p - r_c / s)
            dx = _chol_solve(factor, rhs)
            a_dx = _apply_a(prob, dx)
            ds = -r_p - a_dx
            dz = w * (a_dx + r_p) - r_c / s
            alpha = jnp.minimum(_max_step(s, ds), _max_step(z, dz))
            mu_a = jnp.sum((s + alpha * ds) * (z + alpha * dz), axis=0) / m
            sigma = jnp.clip(mu_a / jnp.maximum(mu, tiny), 0.0, 1.0) ** 3
            return dx, alpha, ds, dz, sigma

        zeros_m = jnp.zeros_like(s)
        init = (jnp.zeros_like(x), jnp.zeros_like(mu), zeros_m, zeros_m, jnp.zeros_like(mu))
        dx, alpha, ds, dz, _ = jax.lax.fori_loop(0, 2, newton, init)
        alpha = _STEP_FRACTION * alpha
        x = x + alpha * dx
        s = jnp.maximum(s + alpha * ds, tiny)
        z = jnp.maximum(z + alpha * dz, tiny)
        return x, s, z, best

    x0, s0, z0 = _initial_point(prob)
    never = jnp.full(x0.shape[1:], jnp.inf, x0.dtype)
    x, s, z, best = jax.lax.fori_loop(0, n_iterations, body, (x0, s0, z0, (x0, s0, z0, never)))
    best = keep_best(best, x, s, z, residuals(x, s, z)[3])
    return best[0], best[1], best[2]


def _batch_last_vmap(kernel):
    """Make ``jax.vmap`` of a batch-last kernel fold the mapped axis into the kernel's own batch axis.

    ``kernel`` takes and returns pytrees of arrays that all end in the same batch axis ``B``. Plain vmap would add
    the mapped axis in front and run the kernel's small per-scene loops once per scene; the rule instead merges it
    into the trailing axis, ``(V, ..., B) -> (..., B * V)``, so ``vmap(solve_structured)`` runs the same wide
    elementwise loops as ``solve_structured_batch`` (nested vmaps fold in one after another).
    """
    wrapped = jax.custom_batching.custom_vmap(kernel)

    @wrapped.def_vmap
    def rule(axis_size, in_batched, *args):
        def merge(a, batched):
            if not batched:
                a = jnp.broadcast_to(a, (axis_size, *a.shape))
            a = jnp.moveaxis(a, 0, -1)
            return a.reshape(*a.shape[:-2], a.shape[-2] * axis_size)

        def split(a):
            a = a.reshape(*a.shape[:-1], a.shape[-1] // axis_size, axis_size)
            return jnp.moveaxis(a, -1, 0)

        out = wrapped(*jax.tree_util.tree_map(merge, list(args), in_batched))
        out = jax.tree_util.tree_map(split, out)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return wrapped


@lru_cache(maxsize=None)
def _iterate_kernel(n_iterations: int):
    """``(hd, f, normal, c) -> (x, s, z)``, batch-last, with the batch-folding vmap rule."""
    return _batch_last_vmap(lambda hd, f, normal, c: _iterate(_Problem(hd, f, normal, c), n_iterations))


def _adjoint_factor(prob: _Problem, s: jax.Array, z: jax.Array) -> tuple[jax.Array, _Factor]:
    # Active-set weights for the adjoint: binding rows (z > s) act as equalities, the rest drop out. This is
    # the exact gradient away from switches (the clamped barrier weights z / s would blur it by ~H / w).
    w = jnp.where(z > s, jnp.asarray(_W_ADJOINT[np.dtype(s.dtype)], s.dtype), jnp.zeros((), s.dtype))
    return w, _cholesky(_entry_table(prob, w), prob.hd)


def _adjoint(res: _Residuals, x_bar: jax.Array, z_bar: jax.Array):
    """Adjoint of the KKT system [[H, 0, A'], [A, I, 0], [0, Z, S]] at the solution, reduced to one K solve."""
    prob, x, z, w = res.prob, res.x, res.z, res.w
    n_agents, n_pairs = _sizes(prob)
    active = w > 0
    z_bar = jnp.where(active, z_bar, 0.0)  # inactive duals are identically zero at the solution

    def regularised_solve(r_x, r_c):
        """``[[H, A_a'], [A_a, -1/w]] [dx; dc] = [r_x; r_c]`` through the factor of ``H + A' diag(w) A``."""
        d_x = _chol_solve(res.factor, r_x + _apply_at(prob, w * r_c))
        return d_x, w * (_apply_a(prob, d_x) - r_c)

    # Refine towards the exact system [[H, A_a'], [A_a, 0]] [lam_x; lam_c] = [x_bar; z_bar_a].
    def refine(_, lam):
        lam_x, lam_c = lam
        r_x = x_bar - prob.hd * lam_x - _apply_at(prob, lam_c)
        r_c = jnp.where(active, z_bar - _apply_a(prob, lam_x), 0.0)
        d_x, d_c = regularised_solve(r_x, r_c)
        return lam_x + d_x, lam_c + d_c

    lam_x, lam_c = jax.lax.fori_loop(0, _ADJOINT_REFINEMENTS, refine, regularised_solve(x_bar, z_bar))
    hd_bar = -lam_x * x
    f_bar = -lam_x
    c_bar = lam_c
    lam_diff = _pair_difference(lam_x[:-1].reshape(n_agents, 2, -1))  # (P, 2, B)
    x_diff = _pair_difference(x[:-1].reshape(n_agents, 2, -1))
    normal_bar = z[:n_pairs, None] * lam_diff + lam_c[:n_pairs, None] * x_diff
    return hd_bar, f_bar, normal_bar, c_bar


_adjoint_factor_kernel = _batch_last_vmap(_adjoint_factor)
_adjoint_kernel = _batch_last_vmap(_adjoint)


@partial(jax.custom_vjp, nondiff_argnums=(4,))
def _solve_batch_last(hd, f, normal, c, n_iterations):
    x, _, z = _iterate_kernel(n_iterations)(hd, f, normal, c)
    return x, z


def _solve_fwd(hd, f, normal, c, n_iterations):
    prob = _Problem(hd, f, normal, c)
    x, s, z = _iterate_kernel(n_iterations)(hd, f, normal, c)
    w, factor = _adjoint_factor_kernel(prob, s, z)
    return (x, z), _Residuals(prob, x, z, w, factor)


def _solve_bwd(n_iterations, res: _Residuals, cotangents):
    return _adjoint_kernel(res, *cotangents)


_solve_batch_last.defvjp(_solve_fwd, _solve_bwd)


def _constraint_rhs(rows: PairRows, lower: jax.Array, upper: jax.Array) -> jax.Array:
    """``c`` of ``dense_inequalities`` for leading-batch inputs: ``(B, m)``."""
    batch = rows.h.shape[0]
    zeros = jnp.zeros((batch, 1), rows.h.dtype)
    return jnp.concatenate([rows.h, upper.reshape(batch, -1), -lower.reshape(batch, -1), zeros], axis=1)


def solve_structured_batch(qp, params) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Solve a batch of filter QPs stacked on a leading axis (``FilterQP`` with ``hess_diag (B, n)`` etc.).

    Returns ``x (B, n)``, duals ``(B, m)`` in the ``dense_inequalities`` ordering and the iteration count ``()``.
    Differentiable (implicitly, see the module docstring).
    """
    dtype = qp.hess_diag.dtype
    n_iterations = params.iterations if params.iterations is not None else default_iterations(dtype)
    c = _constraint_rhs(qp.rows, qp.lower.astype(dtype), qp.upper.astype(dtype))
    x, z = _solve_batch_last(
        qp.hess_diag.T,
        qp.linear.T,
        jnp.transpose(qp.rows.normal.astype(dtype), (1, 2, 0)),
        c.T,
        int(n_iterations),
    )
    return x.T, z.T, jnp.asarray(n_iterations, jnp.int32)


def solve_structured(qp, params) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Solve one filter QP: ``x (n,)``, duals ``(m,)`` (``dense_inequalities`` order), iterations ``()``.

    Under ``jax.vmap`` (nested or not) the kernels fold the mapped axes into their batch-last axis, so a vmap of
    this function runs the same batched interior point (and adjoint) as ``solve_structured_batch``.
    """
    batched = jax.tree_util.tree_map(lambda a: a[None], qp)
    x, z, iters = solve_structured_batch(batched, params)
    return x[0], z[0], iters


def structured_kkt_residual(qp, x: jax.Array, duals: jax.Array) -> jax.Array:
    """Same quantity as ``filter.kkt_residual`` for one scene, computed from the pair structure (no dense A)."""
    dtype = qp.hess_diag.dtype
    c = _constraint_rhs(jax.tree_util.tree_map(lambda a: a[None], qp.rows), qp.lower[None], qp.upper[None])[0]
    prob = _Problem(qp.hess_diag[:, None], qp.linear[:, None], qp.rows.normal.astype(dtype)[:, :, None], c[:, None])
    z = duals[:, None]
    stationarity = prob.hd * x[:, None] + prob.f + _apply_at(prob, z)
    gap = prob.c - _apply_a(prob, x[:, None])
    return jnp.max(
        jnp.stack(
            [
                jnp.max(jnp.abs(stationarity)),
                jnp.max(jnp.maximum(-gap, 0.0)),
                jnp.max(jnp.abs(z * gap)),
                jnp.max(jnp.maximum(-z, 0.0)),
            ]
        )
    )
