"""Structure-exploiting primal-dual interior point for the responsibility filter QP (``FilterQP``).

Problem (one scene, ``n = 2N + 1`` variables ``x = [u_1x, u_1y, ..., u_Nx, u_Ny, eps]``, ``P = C(N, 2)`` pairs):

    min 0.5 x' diag(hess_diag) x + linear' x
    s.t. A x <= c   with rows, in the ``dense_inequalities`` order,
         pairs  -(c_i.u_i + c_j.u_j + eps) <= h_p     (P rows, 5 nonzeros each; ``PairRows.coef_i, coef_j``)
         upper   u <= upper                           (2N rows)
         lower  -u <= -lower                          (2N rows)
         slack  -eps <= 0                             (1 row)

Method: Mehrotra predictor-corrector with a fixed iteration count (no data-dependent control flow, so a batch
runs in lockstep). Each iteration eliminates slacks and multipliers and factors the reduced ``n x n`` matrix

    K = diag(hess_diag + box weights) + sum_p w_p a_p a_p'      (w = z / s, a_p the pair row)

which is assembled directly from per-pair 2x2 blocks (no dense ``A``): pair p adds ``w c_i c_i'`` at (i, i),
``w c_j c_j'`` at (j, j), ``w c_i c_j'`` at (i, j) and its transpose at (j, i) (``_entry_table``). Two kernels,
switched by N: up to ``UNROLL_MAX_AGENTS`` agents a Cholesky unrolled over columns and vectorised across the
batch, with pair sums as static slices (the fastest at small N); above, pair sums are gathers and two segment
sums and K is factored by one batched LAPACK Cholesky of its equilibrated form (``_dense_cholesky``), so the
traced graph, hence the compile time, does not grow with N. Arrays are laid out batch-last, ``(..., B)``, so
every operation is a wide elementwise loop over scenes.

float32 safeguards: the barrier weights ``z / s`` are clamped to ``[0, w_max]`` (``1e6`` in float32, ``1e12`` in
float64) and each Cholesky pivot is floored at its Hessian diagonal entry, which is a proven lower bound
(``K >= diag(hess_diag)``), so the factor never sees a zero or negative pivot from round-off. Each scene returns
the iterate with the smallest KKT merit ``max(|r_dual|, |r_primal|, max s z)`` visited: once a slack reaches the
float32 floor while its multiplier is large, the clamped weight makes the Newton step inconsistent and a
converged scene could jump away again (more iterations make that worse, not better; docs/filter.md).

Iterations (``FilterParams.iterations`` overrides): 10 in float32, 20 in float64. Convergence is judged by
``scaled_residual`` (every KKT condition in units of ``x`` relative to ``1 + |x|``) against ``TOL_FLOAT32 = 3e-4``
/ ``TOL_FLOAT64 = 1e-8``; scenes that miss it are re-solved in float64 (``_resolve_failures``, only when some scene
failed; its polish tries the ``z > s`` active set, then the gap-guessed ones of ``POLISH_GAPS``, keeping per scene
the smallest residual, so a scene's result never depends on its chunk-mates). The accuracy this gives against an
independent reference is measured in docs/filter.md ("Accuracy"); the tested bound is: converged implies within
1e-5 (float64) / 2e-2 (float32) of the reference (``tests/test_filter_properties.py``,
``tests/test_filter_coupled.py``).

Gradients: ``jax.custom_vjp`` differentiates the KKT conditions implicitly at the returned point, never through
the unrolled loop. Gradients reach ``hess_diag, linear, rows.coef_i, rows.coef_j, rows.h, lower, upper`` (hence
gamma, u_des and the states through ``build_qp``). The adjoint treats the active set of the solution (rows with
``z > s``) as equalities and solves ``[[H, A_a'], [A_a, 0]]`` exactly: a regularised factor ``H + w A_a' A_a``
with moderate ``w`` (1e8 float64, 1e4 float32) preconditions a few steps of iterative refinement (a single solve
with a huge ``w`` is too ill-conditioned, docs/filter.md). Tested: away from active-set switches the gradient
matches the closed form to 1e-8 and central differences to 1e-5; at a switch it is one of the two one-sided
values (finite and bounded).
"""

from __future__ import annotations

from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from resp_env.cbf import PairRows, pair_indices

ITERATIONS_FLOAT32 = 10
ITERATIONS_FLOAT64 = 20
_W_MAX = {np.dtype(np.float32): 1e6, np.dtype(np.float64): 1e12}
_TINY = {np.dtype(np.float32): 1e-20, np.dtype(np.float64): 1e-200}
_STEP_FRACTION = 0.99
# Adjoint: active rows are equalities, imposed by a regularised (penalty) factor of moderate weight plus iterative
# refinement on the exact equality-constrained system. A huge penalty (1e12) instead would make K so ill-conditioned
# that float64 round-off alone spoils the gradient (docs/filter.md). Each refinement step contracts the error by
# about max(|A H^-1 A'| / w, cond(K) eps_mach): ~1e-6 (float64), ~1e-2 (float32).
_W_ADJOINT = {np.dtype(np.float32): 1e4, np.dtype(np.float64): 1e8}
_ADJOINT_REFINEMENTS = 3
TOL_FLOAT32 = 3e-4
TOL_FLOAT64 = 1e-8
RESOLVE_FACTOR = 4
RESOLVE_CHUNK = 16
POLISH_REFINEMENTS = 6
POLISH_GAPS = (1e-4, 3e-3, 3e-2)  # relative gaps of the active-set guesses of the re-solve's polish
RESOLVE_REFINEMENTS = 0
UNROLL_MAX_AGENTS = 8
# Dense path: relative diagonal jitter of the equilibrated K (unit diagonal), a few units of round-off.
_JITTER = {np.dtype(np.float32): 1e-6, np.dtype(np.float64): 1e-14}


def default_iterations(dtype) -> int:
    """Fixed iteration count for a dtype (float32: 10, float64: 20)."""
    return ITERATIONS_FLOAT64 if jnp.dtype(dtype) == jnp.float64 else ITERATIONS_FLOAT32


def _pair_start(n_agents: int, i: int) -> int:
    """Pairs run (0,1), (0,2), ..., (0,N-1), (1,2), ...: agent i's pairs with later agents start here."""
    return i * n_agents - i * (i + 1) // 2


def _pair_index(n_agents: int, i: int, k: int) -> int:
    return _pair_start(n_agents, i) + (k - i - 1)


class _Problem(NamedTuple):
    """One batch of QPs, batch-last: ``hd, f (n, B)``, ``coef_i, coef_j (P, 2, B)`` (pair p's coefficients of
    ``u_i`` and ``u_j``), ``c (m, B)`` (dense order); ``pair_i, pair_j (P, B)`` int32: the agents of each row slot
    of pruned rows (``resp_env.pruning``), ``None`` for the static list of all C(N,2) pairs."""

    hd: jax.Array
    f: jax.Array
    coef_i: jax.Array
    coef_j: jax.Array
    c: jax.Array
    pair_i: jax.Array | None = None
    pair_j: jax.Array | None = None

    @property
    def runtime_pairs(self) -> bool:
        return self.pair_i is not None

    def map_arrays(self, fn, floats_only: bool = False) -> "_Problem":
        """``fn`` applied to every array (``floats_only``: the float ones; the pair indices pass unchanged)."""
        def apply(a, is_float):
            if a is None or (floats_only and not is_float):
                return a
            return fn(a)
        return _Problem(*(apply(a, k < 5) for k, a in enumerate(self)))


class _Factor(NamedTuple):
    """Cholesky factor of K by columns: ``diag[j] (B,)`` and ``sub[j] (n - j - 1, B)`` (rows below j)."""

    diag: tuple
    sub: tuple


class _DenseFactor(NamedTuple):
    """Cholesky factor of the equilibrated K: ``lower (n, n, B)`` with ``K ~ (S L)(S L)'``, ``scale (n, B)``."""

    lower: jax.Array
    scale: jax.Array


class _Residuals(NamedTuple):
    """What the backward pass needs: the problem, the solution, barrier weights and the stored factor."""

    prob: _Problem
    x: jax.Array
    z: jax.Array
    w: jax.Array
    factor: _Factor | _DenseFactor


def _unrolled(n_agents: int) -> bool:
    """The hand-unrolled kernels (pair slices, column Cholesky) up to ``UNROLL_MAX_AGENTS``; gathers, segment
    sums and a batched LAPACK Cholesky above (compile time independent of N)."""
    return n_agents <= UNROLL_MAX_AGENTS


def _sizes(prob: _Problem) -> tuple[int, int]:
    n_pairs = prob.coef_i.shape[0]
    n_agents = (prob.hd.shape[0] - 1) // 2
    return n_agents, n_pairs


def _gather_slots(v_u: jax.Array, index: jax.Array) -> jax.Array:
    """``v_u (N, ..., B)`` at run-time agent indices ``index (P, B)`` (per scene): ``(P, ..., B)``."""
    index = index.reshape(index.shape[0], *([1] * (v_u.ndim - 2)), index.shape[-1])
    return jnp.take_along_axis(v_u, index, axis=0)


def _scatter_slots(values: jax.Array, index: jax.Array, n_agents: int) -> jax.Array:
    """``out_k = sum_{p: index_p = k} values_p`` per scene: ``(P, ..., B), (P, B) -> (N, ..., B)``."""
    return jax.vmap(lambda v, i: jax.ops.segment_sum(v, i, n_agents), in_axes=(-1, -1), out_axes=-1)(values, index)


def _pair_gather(v_u: jax.Array, prob: _Problem | None = None) -> tuple[jax.Array, jax.Array]:
    """``(v_i, v_j)`` of every pair, ``v_u (N, ..., B) -> 2 x (P, ..., B)``: static slices (fused) up to
    ``UNROLL_MAX_AGENTS``, one gather each above (a graph whose size does not grow with N); per-scene gathers
    for pruned rows (``prob.pair_i``)."""
    n_agents = v_u.shape[0]
    if prob is not None and prob.runtime_pairs:
        return _gather_slots(v_u, prob.pair_i), _gather_slots(v_u, prob.pair_j)
    if n_agents < 2:
        empty = jnp.zeros((0, *v_u.shape[1:]), v_u.dtype)
        return empty, empty
    if not _unrolled(n_agents):
        ii, jj = pair_indices(n_agents)
        return v_u[ii], v_u[jj]
    first = [jnp.broadcast_to(v_u[i : i + 1], (n_agents - 1 - i, *v_u.shape[1:])) for i in range(n_agents - 1)]
    second = [v_u[i + 1 :] for i in range(n_agents - 1)]
    return jnp.concatenate(first, axis=0), jnp.concatenate(second, axis=0)


def _pair_combine(prob: _Problem, v_u: jax.Array) -> jax.Array:
    """``c_i . v_i + c_j . v_j`` of every pair, ``v_u (N, 2, B) -> (P, B)``: one fused block per agent i (its pairs
    with later agents) up to ``UNROLL_MAX_AGENTS``, gathers above. (The form ``c_i . (v_i - v_j) + (c_i + c_j) .
    v_j``, which rounds difference rows exactly as ``n . (v_i - v_j)``, cost ~10% of the N = 6 bench: this runs
    three times per Newton step; docs/filter.md.)"""
    n_agents = v_u.shape[0]
    if n_agents < 2 or not _unrolled(n_agents) or prob.runtime_pairs:
        v_i, v_j = _pair_gather(v_u, prob)
        return jnp.sum(prob.coef_i * v_i + prob.coef_j * v_j, axis=1)
    blocks = []
    for i in range(n_agents - 1):
        start, stop = _pair_start(n_agents, i), _pair_start(n_agents, i + 1)
        v_i, v_j = v_u[i : i + 1], v_u[i + 1 :]
        blocks.append(jnp.sum(prob.coef_i[start:stop] * v_i + prob.coef_j[start:stop] * v_j, axis=1))
    return jnp.concatenate(blocks, axis=0)


def _pair_scatter(first: jax.Array, second: jax.Array, n_agents: int, prob: _Problem | None = None) -> jax.Array:
    """``out_k = sum_{pairs (k, l)} first_p + sum_{pairs (i, k)} second_p``: ``2 x (P, ..., B) -> (N, ..., B)``
    (unrolled slices up to ``UNROLL_MAX_AGENTS``, two segment sums above, per-scene ones for pruned rows)."""
    if prob is not None and prob.runtime_pairs:
        return _scatter_slots(first, prob.pair_i, n_agents) + _scatter_slots(second, prob.pair_j, n_agents)
    if not _unrolled(n_agents):
        ii, jj = pair_indices(n_agents)
        return (jax.ops.segment_sum(first, ii, n_agents, indices_are_sorted=True)
                + jax.ops.segment_sum(second, jj, n_agents))
    out = []
    for k in range(n_agents):
        start = _pair_start(n_agents, k)
        total = jnp.sum(first[start : start + n_agents - 1 - k], axis=0)
        for i in range(k):
            total = total + second[_pair_index(n_agents, i, k)]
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
    pair = -(_pair_combine(prob, v[:-1].reshape(n_agents, 2, -1)) + v_e)
    return jnp.concatenate([pair, v[:-1], -v[:-1], -v_e], axis=0)


def _apply_at(prob: _Problem, t: jax.Array) -> jax.Array:
    """``A' t`` for ``t (m, B)`` -> ``(n, B)``."""
    n_agents, _ = _sizes(prob)
    t_pair, t_up, t_lo, t_eps = _split(prob, t)
    scatter = _pair_scatter(prob.coef_i * t_pair[:, None], prob.coef_j * t_pair[:, None], n_agents, prob)  # (N, 2, B)
    u_part = -scatter.reshape(2 * n_agents, -1) + t_up - t_lo
    e_part = -jnp.sum(t_pair, axis=0, keepdims=True) - t_eps
    return jnp.concatenate([u_part, e_part], axis=0)


def _apply_abs_at(prob: _Problem, t: jax.Array) -> jax.Array:
    """``|A|' |t|`` (the scale of ``A' t`` before cancellation, for round-off-aware residuals): ``(n, B)``."""
    n_agents, _ = _sizes(prob)
    t_pair, t_up, t_lo, t_eps = _split(prob, jnp.abs(t))
    scatter = _pair_scatter(jnp.abs(prob.coef_i) * t_pair[:, None], jnp.abs(prob.coef_j) * t_pair[:, None],
                            n_agents, prob)  # (N, 2, B)
    u_part = scatter.reshape(2 * n_agents, -1) + t_up + t_lo
    e_part = jnp.sum(t_pair, axis=0, keepdims=True) + t_eps
    return jnp.concatenate([u_part, e_part], axis=0)


@lru_cache(maxsize=None)
def _entry_matrix(n_agents: int) -> np.ndarray:
    """``(n, n)`` static gather index: ``K[r, c] = table[index[r, c]]`` for the rows of ``_entry_table``.

    Table rows: the (u_i, u_j) block ``w c_i c_j'`` per pair as ``xx, xy, yx, yy`` (4P; not symmetric for
    coupled rows, its transpose fills (u_j, u_i)), the ``xx, xy, yy`` of every agent's diagonal block (3N), the
    (eps, u) entries (2N), ``K[eps, eps]`` (1).
    """
    n_pairs = n_agents * (n_agents - 1) // 2
    n_u = 2 * n_agents
    diag0, eps0, ee = 4 * n_pairs, 4 * n_pairs + 3 * n_agents, 4 * n_pairs + 5 * n_agents
    entry = np.zeros((n_u + 1, n_u + 1), np.int32)
    sym = ((0, 1), (1, 2))  # component pair (a, b) of a symmetric block -> which of xx, xy, yy
    for i in range(n_agents):
        for a in range(2):
            for b in range(2):
                entry[2 * i + a, 2 * i + b] = diag0 + 3 * i + sym[a][b]
                for k in range(i + 1, n_agents):
                    p = _pair_index(n_agents, i, k)
                    entry[2 * i + a, 2 * k + b] = entry[2 * k + b, 2 * i + a] = 4 * p + 2 * a + b
            entry[n_u, 2 * i + a] = entry[2 * i + a, n_u] = eps0 + 2 * i + a
    entry[n_u, n_u] = ee
    return entry


def _entry_table(prob: _Problem, w: jax.Array) -> jax.Array:
    """The distinct entries of ``K = H + A' diag(w) A`` as ``(4P + 5N + 1, B)`` (see ``_entry_matrix``).

    Pair row ``a_p = -[c_i at u_i, c_j at u_j, 1 at eps]`` adds ``w c_i c_i'`` to agent i's diagonal block,
    ``w c_j c_j'`` to agent j's, ``w c_i c_j'`` at (u_i, u_j), ``w c_i`` / ``w c_j`` at (eps, u_i) / (eps, u_j)
    and ``w`` at (eps, eps)."""
    n_agents, _ = _sizes(prob)
    w_pair, w_up, w_lo, w_eps = _split(prob, w)
    ix, iy = prob.coef_i[:, 0], prob.coef_i[:, 1]
    jx, jy = prob.coef_j[:, 0], prob.coef_j[:, 1]
    wix, wiy, wjx, wjy = w_pair * ix, w_pair * iy, w_pair * jx, w_pair * jy
    # (u_i y, u_j x) as (w c_j[x]) c_i[y]: for a difference row it then rounds exactly as its (x, y) mirror,
    # i.e. as the symmetric block -w n n' did.
    cross = jnp.stack([wix * jx, wix * jy, wjx * iy, wiy * jy], axis=1)  # (P, 4, B)
    own_i = jnp.stack([wix * ix, wix * iy, wiy * iy], axis=1)  # (P, 3, B)
    own_j = jnp.stack([wjx * jx, wjx * jy, wjy * jy], axis=1)
    box = (prob.hd[:-1] + w_up + w_lo).reshape(n_agents, 2, -1)
    agent = _pair_scatter(own_i, own_j, n_agents, prob)
    agent = agent + jnp.stack([box[:, 0], jnp.zeros_like(box[:, 0]), box[:, 1]], axis=1)
    eps_col = _pair_scatter(jnp.stack([wix, wiy], axis=1), jnp.stack([wjx, wjy], axis=1), n_agents, prob)
    k_ee = prob.hd[-1:] + jnp.sum(w_pair, axis=0, keepdims=True) + w_eps
    batch = prob.hd.shape[-1]
    return jnp.concatenate(
        [cross.reshape(-1, batch), agent.reshape(-1, batch), eps_col.reshape(-1, batch), k_ee], axis=0
    )


def _assemble_k(prob: _Problem, table: jax.Array) -> jax.Array:
    """K ``(n, n, B)`` from its entry table: one static gather; for pruned rows (run-time pairs) the gather of
    the agents' own blocks and the slack entries, then a per-scene scatter-add of each slot's (u_i, u_j) block
    and its transpose."""
    n_agents = (prob.hd.shape[0] - 1) // 2
    if not prob.runtime_pairs:
        return table[_entry_matrix(n_agents)]
    n_pairs = prob.coef_i.shape[0]
    own = jnp.concatenate([jnp.zeros_like(table[:1]), table[4 * n_pairs:]], axis=0)
    k = own[_entry_matrix_own(n_agents)]
    comp_i = jnp.asarray([0, 0, 1, 1], jnp.int32)[None, :, None]
    comp_j = jnp.asarray([0, 1, 0, 1], jnp.int32)[None, :, None]
    rows = (2 * prob.pair_i[:, None, :] + comp_i).reshape(4 * n_pairs, -1)  # (4P, B)
    cols = (2 * prob.pair_j[:, None, :] + comp_j).reshape(4 * n_pairs, -1)
    cross = table[: 4 * n_pairs]

    def add(kb, r, c, v):
        return kb.at[r, c].add(v).at[c, r].add(v)

    return jax.vmap(add, in_axes=(-1, -1, -1, -1), out_axes=-1)(k, rows, cols, cross)


@lru_cache(maxsize=None)
def _entry_matrix_own(n_agents: int) -> np.ndarray:
    """``_entry_matrix`` for a table without pair cross blocks: ``[0, agents' blocks (3N), slack entries
    (2N), K[eps, eps]]``; the (u_i, u_j) blocks of distinct agents point to the leading 0."""
    full = _entry_matrix(n_agents)
    n_pairs = n_agents * (n_agents - 1) // 2
    return np.where(full >= 4 * n_pairs, full - 4 * n_pairs + 1, 0).astype(np.int32)


def _cholesky(prob: _Problem, table: jax.Array):
    """Factor K (given by its entry table; pivots floored at ``prob.hd``): ``_unrolled_cholesky`` up to
    ``UNROLL_MAX_AGENTS`` agents with the static pair list, else ``_dense_cholesky``."""
    pivot_floor = prob.hd
    k = _assemble_k(prob, table)  # (n, n, B)
    if _unrolled((pivot_floor.shape[0] - 1) // 2) and not prob.runtime_pairs:
        return _unrolled_cholesky(k, pivot_floor)
    return _dense_cholesky(k, pivot_floor)


def _unrolled_cholesky(trailing: jax.Array, pivot_floor: jax.Array) -> _Factor:
    """Right-looking Cholesky of ``K (n, n, B)``, unrolled over columns and vectorised over the batch; each pivot
    is floored at ``pivot_floor (n, B)``. One rank-1 update of the dense trailing block per column keeps the
    traced graph O(n) ops (the left-looking form was O(n^2) and dominated compile time)."""
    n = pivot_floor.shape[0]
    diag, sub = [], []
    for j in range(n):
        pivot = jnp.sqrt(jnp.maximum(trailing[0, 0], pivot_floor[j]))
        column = trailing[1:, 0] / pivot
        diag.append(pivot)
        sub.append(column)
        trailing = trailing[1:, 1:] - column[:, None] * column[None, :]
    return _Factor(tuple(diag), tuple(sub))


def _dense_cholesky(k: jax.Array, pivot_floor: jax.Array) -> _DenseFactor:
    """Batched LAPACK Cholesky of the equilibrated ``D^-1/2 K D^-1/2 + jitter I`` (``D = diag K``, floored at
    ``pivot_floor``): one call whatever N, so the traced graph does not grow with the matrix."""
    kb = jnp.moveaxis(k, -1, 0)  # (B, n, n)
    n = kb.shape[-1]
    scale = jnp.sqrt(jnp.maximum(jnp.diagonal(kb, axis1=1, axis2=2), pivot_floor.T))  # (B, n)
    equilibrated = kb / (scale[:, :, None] * scale[:, None, :])
    jitter = _JITTER[np.dtype(k.dtype)]
    lower = jnp.linalg.cholesky(equilibrated + jitter * jnp.eye(n, dtype=k.dtype))
    return _DenseFactor(jnp.moveaxis(lower, 0, -1), scale.T)


def _chol_solve(factor, rhs: jax.Array) -> jax.Array:
    """Solve ``L L' x = rhs`` for ``rhs (n, B)``."""
    if isinstance(factor, _DenseFactor):
        y = _forward_substitution(factor.lower, rhs / factor.scale)
        return _back_substitution(factor.lower, y) / factor.scale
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


def _forward_substitution(lower: jax.Array, rhs: jax.Array) -> jax.Array:
    """Solve ``L y = rhs`` for ``L (n, n, B)`` lower triangular, ``rhs (n, B)``, batch-last: one row per loop step,
    each a dot product vectorised across the batch (``y`` is 0 beyond the current row, so the full-width dot is
    the partial sum). Several times faster on CPU than XLA's batched triangular solve with one right-hand side."""
    def row(i, y):
        l_i = jax.lax.dynamic_index_in_dim(lower, i, 0, keepdims=False)  # (n, B)
        value = (jax.lax.dynamic_index_in_dim(rhs, i, 0, keepdims=False) - jnp.sum(l_i * y, axis=0))
        return jax.lax.dynamic_update_index_in_dim(y, value / jax.lax.dynamic_index_in_dim(l_i, i, 0, False), i, 0)

    return jax.lax.fori_loop(0, rhs.shape[0], row, jnp.zeros_like(rhs))


def _back_substitution(lower: jax.Array, rhs: jax.Array) -> jax.Array:
    """Solve ``L' x = rhs`` (``_forward_substitution``'s layout), from the last row up, column ``i`` of ``L`` per
    step."""
    n = rhs.shape[0]

    def row(k, x):
        i = n - 1 - k
        l_i = jax.lax.dynamic_index_in_dim(lower, i, 1, keepdims=False)  # column i: (n, B)
        value = jax.lax.dynamic_index_in_dim(rhs, i, 0, keepdims=False) - jnp.sum(l_i * x, axis=0)
        return jax.lax.dynamic_update_index_in_dim(x, value / jax.lax.dynamic_index_in_dim(l_i, i, 0, False), i, 0)

    return jax.lax.fori_loop(0, n, row, jnp.zeros_like(rhs))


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


def _iterate(prob: _Problem, n_iterations: int, refinements: int = 0) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``n_iterations`` Mehrotra steps from ``_initial_point``; ``refinements`` steps of iterative refinement of
    each Newton solve against ``K = H + A' diag(w) A`` (the re-solve uses them: the floored pivots and float32
    round-off otherwise limit the accuracy of scenes with tiny weights)."""
    return _best_point(prob, _mehrotra(prob, _start_carry(prob), n_iterations, refinements))


def _start_carry(prob: _Problem):
    """The loop state of ``_mehrotra`` at ``_initial_point``: ``(x, s, z, best)``, ``best`` the best point so far
    and its merit (none yet)."""
    x0, s0, z0 = _initial_point(prob)
    never = jnp.full(x0.shape[1:], jnp.inf, x0.dtype)
    return x0, s0, z0, (x0, s0, z0, never)


def _kkt_merit(prob: _Problem, x, s, z):
    """``(r_d, r_p, s z, merit (B,))``: the KKT residuals and ``max(|r_dual|, |r_primal|, max s z)``."""
    r_d = prob.hd * x + prob.f + _apply_at(prob, z)
    r_p = _apply_a(prob, x) + s - prob.c
    sz = s * z
    merit = jnp.maximum(jnp.max(jnp.abs(r_d), axis=0), jnp.max(jnp.maximum(jnp.abs(r_p), sz), axis=0))
    return r_d, r_p, sz, merit


def _keep_best(best, x, s, z, merit):
    """Per scene, the iterate with the smallest KKT merit so far. In float32 a scene whose slack reaches the
    round-off floor while its multiplier is large (clamped barrier weight) can take a bad step after it has
    converged; without this the returned point was up to 1e3x worse than the best one visited."""
    better = merit < best[3]
    pick = lambda new, old: jnp.where(better, new, old)  # noqa: E731
    return pick(x, best[0]), pick(s, best[1]), pick(z, best[2]), jnp.minimum(merit, best[3])


def _best_point(prob: _Problem, carry) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The best point of a ``_mehrotra`` loop state, its current iterate included."""
    x, s, z, best = carry
    best = _keep_best(best, x, s, z, _kkt_merit(prob, x, s, z)[3])
    return best[0], best[1], best[2]


def _mehrotra(prob: _Problem, carry, n_iterations, refinements: int = 0):
    """``n_iterations`` (static or traced) Mehrotra steps from the loop state ``carry`` (``_start_carry``);
    returns the new state, so a solve can be continued where it stopped (the same iterates as one longer loop)."""
    tiny = _TINY[np.dtype(prob.hd.dtype)]
    m = prob.c.shape[0]

    def body(_, carry):
        x, s, z, best = carry
        w = _weights(s, z)
        factor = _cholesky(prob, _entry_table(prob, w))
        r_d, r_p, sz, merit = _kkt_merit(prob, x, s, z)
        best = _keep_best(best, x, s, z, merit)
        mu = jnp.sum(sz, axis=0) / m

        def newton(_, state):
            # Pass 0 is the predictor (affine scaling, the carried ds, dz and sigma are 0); pass 1 the corrector
            # with centring sigma * mu and the second-order term of the predictor. One traced copy of the solve.
            _, _, ds_prev, dz_prev, sigma = state
            r_c = sz + ds_prev * dz_prev - sigma * mu
            rhs = -r_d - _apply_at(prob, w * r_p - r_c / s)
            dx = _chol_solve(factor, rhs)
            for _ in range(refinements):
                dx = dx + _chol_solve(factor, rhs - prob.hd * dx - _apply_at(prob, w * _apply_a(prob, dx)))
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

    return jax.lax.fori_loop(0, n_iterations, body, carry)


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


def _row_curvature(prob: _Problem) -> jax.Array:
    """Per inequality row ``(m, B)``, the smallest Hessian entry among the variables it touches (pairs: the two
    agents' weights; boxes: the component's; slack row: the slack's). A multiplier error ``dz`` on row r moves
    ``x`` by at most about ``dz / curvature_r``."""
    n_agents, _ = _sizes(prob)
    agent = prob.hd[:-1:2]  # (N, B): x and y share the agent's weight
    h_i, h_j = _pair_gather(agent, prob)

    def per_unit(h_k, coef):  # H_k / |c_k|: how little x_k moves per unit multiplier (inf: the row skips agent k)
        size = jnp.sqrt(jnp.sum(coef**2, axis=1))
        return jnp.where(size > 0, h_k / jnp.where(size > 0, size, 1.0), jnp.inf)

    pair = jnp.minimum(per_unit(h_i, prob.coef_i), per_unit(h_j, prob.coef_j))
    pair = jnp.where(jnp.isfinite(pair), pair, jnp.minimum(h_i, h_j))  # inert rows: as a unit difference row
    return jnp.concatenate([pair, prob.hd[:-1], prob.hd[:-1], prob.hd[-1:]], axis=0)


def scaled_residual(prob: _Problem, x: jax.Array, z: jax.Array) -> jax.Array:
    """Scale-relative KKT residual per scene ``(B,)`` (``inf`` where ``x`` or ``z`` is not finite).

    Every condition is measured in units of ``x`` relative to ``1 + |x|`` (``x_u``: the controls), so the figure
    bounds the error the residual can cause, at any size of the data and for tiny weights alike:
    stationarity row by row, ``|r_k| / (H_k (1 + |x_k|) + |f_k| + (|A|' |z|)_k)`` (in an unconstrained direction
    the error of ``x_k`` is ``r_k / H_k``; ``|A|' |z|`` is the size of the terms that cancel in ``A' z``, so
    round-off in large opposing multipliers is not mistaken for an error); each inequality's violation against
    ``1 + |c_r|``; complementarity as
    ``min(z_r / (kappa_r (1 + max |x_u|)), gap_r / (1 + |c_r|))`` with ``kappa_r`` the row's smallest Hessian
    entry (a row is either slack with a multiplier too small to move ``x``, or tight); negative multipliers
    on the same scale.
    """
    hx = prob.hd * x
    at_z = _apply_at(prob, z)
    r_d = hx + prob.f + at_z
    row_scale = prob.hd * (1.0 + jnp.abs(x)) + jnp.abs(prob.f) + _apply_abs_at(prob, z)
    stationarity = jnp.max(jnp.abs(r_d) / row_scale, axis=0)
    dual_scale = _row_curvature(prob) * (1.0 + jnp.max(jnp.abs(x[:-1]), axis=0))
    rel_gap = (prob.c - _apply_a(prob, x)) / (1.0 + jnp.abs(prob.c))
    primal = jnp.max(jnp.maximum(-rel_gap, 0.0), axis=0)
    complementarity = jnp.max(jnp.minimum(jnp.abs(z) / dual_scale, jnp.abs(rel_gap)), axis=0)
    dual = jnp.max(jnp.maximum(-z, 0.0) / dual_scale, axis=0)
    residual = jnp.maximum(jnp.maximum(stationarity, primal), jnp.maximum(complementarity, dual))
    finite = jnp.all(jnp.isfinite(x), axis=0) & jnp.all(jnp.isfinite(z), axis=0)
    return jnp.where(finite & jnp.isfinite(residual), residual, jnp.inf)


def default_tolerance(dtype) -> float:
    """``scaled_residual`` under which a solve counts as converged (float32: ``TOL_FLOAT32``, float64:
    ``TOL_FLOAT64``); see the module docstring for the accuracy they imply."""
    return TOL_FLOAT64 if jnp.dtype(dtype) == jnp.float64 else TOL_FLOAT32


def _x64_enabled() -> bool:
    return jax.dtypes.canonicalize_dtype(jnp.float64) == jnp.float64


def _with_runtime_pairs(prob: _Problem) -> _Problem:
    """``prob`` with its static pair list given as run-time pair indices (``(P, B)`` int32), so its kernels are the
    gather / segment-sum / LAPACK ones whose program does not grow with N, not the unrolled ones. The re-solve
    runs on it: it is rare, and its unrolled copy made up most of the filter's program (compile and load time)."""
    if prob.runtime_pairs:
        return prob
    n_agents, n_pairs = _sizes(prob)
    batch = prob.hd.shape[-1]
    ii, jj = (jnp.broadcast_to(jnp.asarray(a, jnp.int32)[:, None], (n_pairs, batch)) for a in pair_indices(n_agents))
    return prob._replace(pair_i=ii, pair_j=jj)


def _resolve_chunk(sub: _Problem, start, residual_start, valid, n_iterations: int, tol: float):
    """Best of the first-pass point, its ``z > s`` polish, its gap-guessed polishes (``_polish``) and a
    longer cold solve with its polishes (each stage only for scenes the earlier ones left failing), in float64:
    ``(x, s, z, residual)`` in the input dtype."""
    dtype = sub.hd.dtype
    with jax.enable_x64(True):
        # float64 even when JAX runs in float32 (the switch only affects the types traced here; every value is
        # cast back before it leaves): float32's round-off floor, not the iteration count, is what fails there.
        wide = _with_runtime_pairs(sub.map_arrays(lambda a: a.astype(jnp.float64), floats_only=True))
        start = tuple(a.astype(jnp.float64) for a in start)

        def judged(cand):  # in the problem's own dtype: that is the point the caller receives
            return scaled_residual(sub, cand[0].astype(dtype), cand[2].astype(dtype)).astype(jnp.float64)

        x2, s2, z2 = start
        best = residual_start.astype(jnp.float64)

        def keep(point, best, cands, residuals, allowed):
            """Take each candidate in turn where it lowers the residual (and ``allowed``); ``residuals (K, B)``."""
            for k, cand in enumerate(cands):
                take = (residuals[k] < best) & allowed
                point = tuple(jnp.where(take, new, old) for new, old in zip(cand, point))
                best = jnp.minimum(best, residuals[k])
            return point, best

        # Cheapest first, each stage only for the scenes the previous ones left failing, and decided per scene:
        # a scene takes a later stage's candidates only when its own earlier ones failed, so its result never
        # depends on its chunk-mates (the conds only decide whether a stage is computed at all).
        # Stage 0 polishes the first pass's point: its ``z > s`` polish, then (only while some scene still fails)
        # its gap-guessed polishes. Stages 1 and 2 are a cold solve of RESOLVE_FACTOR x max(n_iterations,
        # ITERATIONS_FLOAT64) iterations in all: the first 1 / RESOLVE_FACTOR of them, then the rest (continuing
        # the same iterates, so stage 2 ends where one long loop would), each only while some scene still fails
        # and judged with its best point and all its polishes. Most cold-solved scenes pass after stage 1, which
        # costs a quarter of the full loop (bench/results/filter_history.md, "Speed at batch 1,024"). One while
        # loop over the three stages, and one over the polishes inside it, keep a single traced copy of the
        # iterations and of the polish (the program's size, hence its compile and load time, was about twice as
        # large with a copy per stage).
        first = max(n_iterations, ITERATIONS_FLOAT64)
        stage_iterations = jnp.asarray([0, first, (RESOLVE_FACTOR - 1) * first], jnp.int32)
        n_gaps = len(POLISH_GAPS)

        def stage_pending(state):
            stage, _, (_, best) = state
            return (stage == 0) | ((stage < 3) & jnp.any(valid & (best > tol)))

        def stage_step(state):
            stage, carry, (point, best) = state
            cold = stage > 0
            carry = _mehrotra(wide, carry, stage_iterations[stage], RESOLVE_REFINEMENTS)  # stage 0: no iterations
            fresh = tuple(jnp.where(cold, new, old) for new, old in zip(_best_point(wide, carry), start))
            allowed = ~cold | (best > tol)
            point, best = keep(point, best, [fresh], jnp.where(cold, judged(fresh), jnp.inf)[None], allowed)

            # The polishes of ``fresh`` in turn (``_polish`` guess 0, then the gap guesses): in stage 0 the gap
            # guesses run only while some scene fails after guess 0, and only a scene that fails may take them.
            def guess_pending(loop):
                guess, _, _, gap_allowed = loop
                return (guess == 0) | ((guess <= n_gaps) & (cold | jnp.any(valid & gap_allowed)))

            def guess_step(loop):
                guess, point, best, gap_allowed = loop
                cand = _polish(wide, *fresh, guess)
                point, best = keep(point, best, [cand], judged(cand)[None], jnp.where(guess == 0, allowed, gap_allowed))
                gap_allowed = jnp.where(guess == 0, jnp.where(cold, allowed, best > tol), gap_allowed)
                return guess + 1, point, best, gap_allowed

            _, point, best, _ = jax.lax.while_loop(guess_pending, guess_step,
                                                   (jnp.zeros((), jnp.int32), point, best, allowed))
            return stage + 1, carry, (point, best)

        _, _, ((x2, s2, z2), best) = jax.lax.while_loop(
            stage_pending, stage_step, (jnp.zeros((), jnp.int32), _start_carry(wide), ((x2, s2, z2), best)))
        return x2.astype(dtype), s2.astype(dtype), z2.astype(dtype), best.astype(dtype)


def _resolve_failures(prob: _Problem, x, s, z, residual0, n_iterations, tol):
    """Re-solve the scenes that failed (``residual0 > tol``, ``residual0 (B,)`` the first pass's ``scaled_residual``,
    computed once by the caller's convergence check) in float64: an exact active-set polish (``_polish``) of the first
    pass's point and, where that is not enough, a cold start with up to ``RESOLVE_FACTOR`` times the iterations
    (in two stages, ``_resolve_chunk``) and its polishes;
    ``RESOLVE_CHUNK`` failing scenes at a time (gathered, so the cost is that of the failures, not of the
    batch). A scene keeps whichever point has the smallest ``scaled_residual``.
    Returns ``(x, s, z, resolved (B,))``."""
    ok = residual0 <= tol
    batch = ok.shape[0]
    chunk = min(batch, RESOLVE_CHUNK)

    def cond(carry):
        return jnp.any(carry[4])

    def body(carry):
        x, s, z, resolved, todo = carry
        (index,) = jnp.nonzero(todo, size=chunk, fill_value=0)
        valid = jnp.arange(chunk) < jnp.sum(todo)
        sub = prob.map_arrays(lambda a: a[..., index])
        start = tuple(a[..., index] for a in (x, s, z))
        x2, s2, z2, best = _resolve_chunk(sub, start, residual0[index], valid, n_iterations, tol)
        better = valid & (best < residual0[index])
        target = jnp.where(better, index, batch)  # out of range: dropped
        put = lambda old, new: old.at[..., target].set(new, mode="drop")  # noqa: E731
        todo = todo.at[jnp.where(valid, index, batch)].set(False, mode="drop")
        resolved = resolved.at[jnp.where(valid, index, batch)].set(True, mode="drop")
        return put(x, x2), put(s, s2), put(z, z2), resolved, todo

    x, s, z, resolved, _ = jax.lax.while_loop(cond, body, (x, s, z, jnp.zeros_like(ok), ~ok))
    return x, s, z, resolved


def _solve_with_fallback(prob: _Problem, n_iterations: int, tol: float):
    """The fixed-count interior point, then (only if some scene missed ``tol``) ``_resolve_failures``.
    Returns ``(x, s, z, resolved)``; ``resolved (B,)`` is float (1.0: the scene was re-solved)."""
    x, s, z = _iterate(prob, n_iterations)
    residual = scaled_residual(prob, x, z)
    ok = residual <= tol
    x, s, z, resolved = jax.lax.cond(
        jnp.all(ok),
        lambda: (x, s, z, jnp.zeros_like(ok)),
        lambda: _resolve_failures(prob, x, s, z, residual, n_iterations, tol),
    )
    return x, s, z, resolved.astype(x.dtype)


@lru_cache(maxsize=None)
def _iterate_kernel(n_iterations: int, tol: float | None, resolve: bool):
    """``(hd, f, coef_i, coef_j, c, pair_i, pair_j) -> (x, s, z, resolved)``, batch-last, with the batch-folding
    vmap rule (``pair_i, pair_j``: ``None`` or the run-time pairs of pruned rows)."""

    def kernel(hd, f, coef_i, coef_j, c, pair_i, pair_j):
        prob = _Problem(hd, f, coef_i, coef_j, c, pair_i, pair_j)
        if not resolve:
            x, s, z = _iterate(prob, n_iterations)
            return x, s, z, jnp.zeros_like(x[0])
        return _solve_with_fallback(prob, n_iterations, default_tolerance(hd.dtype) if tol is None else tol)

    return _batch_last_vmap(kernel)


def _adjoint_factor(prob: _Problem, s: jax.Array, z: jax.Array) -> tuple[jax.Array, _Factor]:
    # Active-set weights for the adjoint: binding rows (z > s) act as equalities, the rest drop out. This is
    # the exact gradient away from switches (the clamped barrier weights z / s would blur it by ~H / w).
    w = jnp.where(z > s, jnp.asarray(_W_ADJOINT[np.dtype(s.dtype)], s.dtype), jnp.zeros((), s.dtype))
    return w, _cholesky(prob, _entry_table(prob, w))


def _active_set_solve(prob: _Problem, w: jax.Array, factor: _Factor, r_x: jax.Array, r_c: jax.Array,
                      refinements: int = _ADJOINT_REFINEMENTS) -> tuple[jax.Array, jax.Array]:
    """Solve ``[[H, A_a'], [A_a, 0]] [l_x; l_c] = [r_x; r_c_a]`` (active rows ``w > 0``; ``l_c = 0`` elsewhere)
    by the regularised factor of ``H + A' diag(w) A`` plus iterative refinement."""
    active = w > 0
    r_c = jnp.where(active, r_c, 0.0)

    def regularised_solve(e_x, e_c):
        """``[[H, A_a'], [A_a, -1/w]] [dx; dc] = [e_x; e_c]`` through the factor of ``H + A' diag(w) A``."""
        d_x = _chol_solve(factor, e_x + _apply_at(prob, w * e_c))
        return d_x, w * (_apply_a(prob, d_x) - e_c)

    def refine(_, lam):
        lam_x, lam_c = lam
        e_x = r_x - prob.hd * lam_x - _apply_at(prob, lam_c)
        e_c = jnp.where(active, r_c - _apply_a(prob, lam_x), 0.0)
        d_x, d_c = regularised_solve(e_x, e_c)
        return lam_x + d_x, lam_c + d_c

    return jax.lax.fori_loop(0, refinements, refine, regularised_solve(r_x, r_c))


def _adjoint(res: _Residuals, x_bar: jax.Array, z_bar: jax.Array):
    """Adjoint of the KKT system [[H, 0, A'], [A, I, 0], [0, Z, S]] at the solution, reduced to one K solve."""
    prob, x, z, w = res.prob, res.x, res.z, res.w
    n_agents, n_pairs = _sizes(prob)
    # Inactive duals are identically zero at the solution, so only the active rows' cotangents matter.
    lam_x, lam_c = _active_set_solve(prob, w, res.factor, x_bar, z_bar)
    hd_bar = -lam_x * x
    f_bar = -lam_x
    c_bar = lam_c
    lam_i, lam_j = _pair_gather(lam_x[:-1].reshape(n_agents, 2, -1), prob)  # (P, 2, B) each
    x_i, x_j = _pair_gather(x[:-1].reshape(n_agents, 2, -1), prob)
    z_pair, lam_pair = z[:n_pairs, None], lam_c[:n_pairs, None]
    coef_i_bar = z_pair * lam_i + lam_pair * x_i
    coef_j_bar = z_pair * lam_j + lam_pair * x_j
    return hd_bar, f_bar, coef_i_bar, coef_j_bar, c_bar


def _polish(prob: _Problem, x, s, z, guess):
    """Exact solve on an active set guessed from an interior point: guess 0 (``guess ()``, int32, may be traced)
    takes rows with ``z > s``, guess ``k >= 1`` rows whose gap ``c - A x`` is below ``POLISH_GAPS[k - 1] (1 + |c|)``.
    Solves ``H x + A_a' z_a = -f``, ``A_a x = c_a`` with ``POLISH_REFINEMENTS`` refinement steps. The caller keeps
    it only where it lowers the residual (a wrong active set gives negative multipliers or violated rows, hence a
    larger residual).

    The gap guesses are for scenes whose multipliers span many orders of magnitude (tiny gammas beside huge ones:
    the weak agents' rows bind with tiny multipliers beside large ones). The global centring keeps such rows away
    from tight long after the rest has converged, so ``z > s`` misses them (issue 18; docs/filter.md)."""
    gaps = jnp.asarray((0.0, *POLISH_GAPS), x.dtype)
    near = prob.c - _apply_a(prob, x) <= gaps[guess] * (1.0 + jnp.abs(prob.c))
    active = jnp.where(guess == 0, z > s, near)
    w = jnp.where(active, jnp.asarray(_W_ADJOINT[np.dtype(s.dtype)], s.dtype), jnp.zeros((), s.dtype))
    factor = _cholesky(prob, _entry_table(prob, w))
    x_p, z_p = _active_set_solve(prob, w, factor, -prob.f, prob.c, POLISH_REFINEMENTS)
    s_p = jnp.maximum(prob.c - _apply_a(prob, x_p), 0.0)
    return x_p, s_p, z_p


_adjoint_factor_kernel = _batch_last_vmap(_adjoint_factor)
_adjoint_kernel = _batch_last_vmap(_adjoint)


@partial(jax.custom_vjp, nondiff_argnums=(7, 8, 9))
def _solve_batch_last(hd, f, coef_i, coef_j, c, pair_i, pair_j, n_iterations, tol, resolve):
    x, _, z, resolved = _iterate_kernel(n_iterations, tol, resolve)(hd, f, coef_i, coef_j, c, pair_i, pair_j)
    return x, z, resolved


def _solve_fwd(hd, f, coef_i, coef_j, c, pair_i, pair_j, n_iterations, tol, resolve):
    prob = _Problem(hd, f, coef_i, coef_j, c, pair_i, pair_j)
    x, s, z, resolved = _iterate_kernel(n_iterations, tol, resolve)(hd, f, coef_i, coef_j, c, pair_i, pair_j)
    w, factor = _adjoint_factor_kernel(prob, s, z)
    return (x, z, resolved), _Residuals(prob, x, z, w, factor)


def _solve_bwd(n_iterations, tol, resolve, res: _Residuals, cotangents):
    x_bar, z_bar, _ = cotangents
    return (*_adjoint_kernel(res, x_bar, z_bar), None, None)  # the pair indices are integers: no cotangent


_solve_batch_last.defvjp(_solve_fwd, _solve_bwd)


def _constraint_rhs(rows: PairRows, lower: jax.Array, upper: jax.Array) -> jax.Array:
    """``c`` of ``dense_inequalities`` for leading-batch inputs: ``(B, m)``."""
    batch = rows.h.shape[0]
    zeros = jnp.zeros((batch, 1), rows.h.dtype)
    return jnp.concatenate([rows.h, upper.reshape(batch, -1), -lower.reshape(batch, -1), zeros], axis=1)


def solve_structured_batch(qp, params) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Solve a batch of filter QPs stacked on a leading axis (``FilterQP`` with ``hess_diag (B, n)`` etc.).

    Returns ``x (B, n)``, duals ``(B, m)`` in the ``dense_inequalities`` ordering, the iteration count ``()``
    and ``resolved (B,)`` (the scene missed the tolerance and was re-solved, see ``_resolve_failures``).
    Differentiable (implicitly, see the module docstring).
    """
    dtype = qp.hess_diag.dtype
    n_iterations = params.iterations if params.iterations is not None else default_iterations(dtype)
    c = _constraint_rhs(qp.rows, qp.lower.astype(dtype), qp.upper.astype(dtype))
    pruned = qp.rows.pair_i is not None
    x, z, resolved = _solve_batch_last(
        qp.hess_diag.T,
        qp.linear.T,
        jnp.transpose(qp.rows.coef_i.astype(dtype), (1, 2, 0)),
        jnp.transpose(qp.rows.coef_j.astype(dtype), (1, 2, 0)),
        c.T,
        qp.rows.pair_i.T if pruned else None,
        qp.rows.pair_j.T if pruned else None,
        int(n_iterations),
        params.tol,
        bool(params.resolve),
    )
    return x.T, z.T, jnp.asarray(n_iterations, jnp.int32), resolved > 0


def solve_structured(qp, params) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Solve one filter QP: ``x (n,)``, duals ``(m,)`` (``dense_inequalities`` order), iterations ``()``,
    ``resolved ()``.

    Under ``jax.vmap`` (nested or not) the kernels fold the mapped axes into their batch-last axis, so a vmap of
    this function runs the same batched interior point (and adjoint) as ``solve_structured_batch``.
    """
    batched = jax.tree_util.tree_map(lambda a: a[None], qp)
    x, z, iters, resolved = solve_structured_batch(batched, params)
    return x[0], z[0], iters, resolved[0]


def structured_kkt_residual(qp, x: jax.Array, duals: jax.Array) -> tuple[jax.Array, jax.Array]:
    """For one scene: the absolute max-norm KKT residual (the one KKT residual of the filter, computed from
    the pair structure, no dense A; ``inf`` when not finite) and the scale-relative ``scaled_residual``."""
    dtype = qp.hess_diag.dtype
    c = _constraint_rhs(jax.tree_util.tree_map(lambda a: a[None], qp.rows), qp.lower[None], qp.upper[None])[0]
    pruned = qp.rows.pair_i is not None
    prob = _Problem(qp.hess_diag[:, None], qp.linear[:, None], qp.rows.coef_i.astype(dtype)[:, :, None],
                    qp.rows.coef_j.astype(dtype)[:, :, None], c[:, None],
                    qp.rows.pair_i[:, None] if pruned else None, qp.rows.pair_j[:, None] if pruned else None)
    absolute, scaled = _kkt_report_kernel(prob, x[:, None], duals[:, None])
    return absolute[0], scaled[0]


def _kkt_report(prob: _Problem, x: jax.Array, z: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Batch-last ``structured_kkt_residual``: ``x (n, B), z (m, B) -> (absolute (B,), scaled (B,))``."""
    stationarity = prob.hd * x + prob.f + _apply_at(prob, z)
    gap = prob.c - _apply_a(prob, x)
    absolute = jnp.maximum(
        jnp.maximum(jnp.max(jnp.abs(stationarity), axis=0), jnp.max(jnp.maximum(-gap, 0.0), axis=0)),
        jnp.maximum(jnp.max(jnp.abs(z * gap), axis=0), jnp.max(jnp.maximum(-z, 0.0), axis=0)),
    )
    scaled = scaled_residual(prob, x, z)
    return jnp.where(jnp.isfinite(scaled), absolute, jnp.inf), scaled


# Under vmap (``batched_filter``'s diagnostics) the report runs as one batch-last kernel, like the solve: the
# per-scene form vmapped over a leading axis cost about 3x as much (bench/results/filter_history.md, "Speed at
# batch 1,024").
_kkt_report_kernel = _batch_last_vmap(_kkt_report)
