"""The responsibility filter against KKT conditions, OSQP, closed forms and finite differences.

Compile time dominates this module, so the default tests share a handful of jit signatures: one padded
12-agent batch (every N in 2..12 embedded by padding), one 3-agent batch of 8 scenes with explicit boxes (closed
form, shares, clamp, infeasible box, gradients) and one float32 6-agent batch. Long checks are marked slow.
"""

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
from scipy import sparse

from resp_env import FilterParams, batched_filter, responsibility_filter
from resp_env.filter import FilterInputs, build_qp, dense_inequalities
from resp_env.cbf import pair_condition, pair_indices
from resp_env.desired import DesiredContext, linear_feedback
from resp_env.dynamics import step

X64 = True  # float64 for this module (tests/conftest.py)

PARAMS = FilterParams()
BATCH = 8
N_MAX = 12
SMALL = 3
batched = jax.jit(batched_filter)


def _boxed(u_des, states, gamma, present, radii, lower, upper):
    return batched_filter(u_des, states, gamma, present, radii, PARAMS, lower, upper)


batched_boxed = jax.jit(_boxed)


def random_scene(rng, n_agents, n_slots):
    """Agents heading towards the centre of a box sized so that several pair constraints bind, padded to
    ``n_slots`` with absent agents (zeros)."""
    spread = 1.5 * np.sqrt(n_agents)
    pos = np.zeros((n_slots, 2))
    vel = np.zeros((n_slots, 2))
    u_des = np.zeros((n_slots, 2))
    gamma = np.ones(n_slots)
    pos[:n_agents] = rng.uniform(-spread, spread, (n_agents, 2))
    vel[:n_agents] = -0.5 * pos[:n_agents] + rng.normal(0.0, 0.5, (n_agents, 2))
    u_des[:n_agents] = rng.normal(0.0, 1.5, (n_agents, 2))
    gamma[:n_agents] = rng.uniform(0.05, 2.0, n_agents)
    present = np.arange(n_slots) < n_agents
    return u_des, np.concatenate([pos, vel], -1), gamma, present, np.full(n_slots, 0.3)


def stack_scenes(scenes, dtype=np.float64):
    parts = [np.stack(p) for p in zip(*scenes)]
    return tuple(jnp.asarray(p, bool if p.dtype == bool else dtype) for p in parts)


N_RANGE = (2, 3, 3, 4, 6, 9, 12, 12)


def n_range_batch():
    rng = np.random.default_rng(12)
    return stack_scenes([random_scene(rng, n, N_MAX) for n in N_RANGE])


def osqp_solution(qp):
    """Reference solution of one structured QP by OSQP at tight tolerances."""
    a, c = (np.asarray(v, np.float64) for v in dense_inequalities(qp))
    solver = osqp.OSQP()
    solver.setup(
        P=sparse.csc_matrix(np.diag(np.asarray(qp.hess_diag, np.float64))),
        q=np.asarray(qp.linear, np.float64),
        A=sparse.csc_matrix(a),
        l=np.full(c.shape, -np.inf),
        u=c,
        eps_abs=1e-11,
        eps_rel=1e-11,
        max_iter=200000,
        polishing=True,
        verbose=False,
    )
    return solver.solve().x


def _qps(args):
    return jax.vmap(lambda u, s, g, p, r: build_qp(FilterInputs(u, s, g, p, r), PARAMS))(*args)[0]


def _check_against_osqp(args, res, atol):
    qps = _qps(args)
    for b in range(args[0].shape[0]):
        x_ref = osqp_solution(jax.tree_util.tree_map(lambda v: v[b], qps))
        np.testing.assert_allclose(np.asarray(res.u[b], np.float64).reshape(-1), x_ref[:-1], atol=atol)
        np.testing.assert_allclose(float(res.slack[b]), x_ref[-1], atol=atol)


def test_n_range_kkt_feasibility_osqp_and_padding():
    """N = 2..12 in one padded batch: KKT < 1e-6, feasible, OSQP within 1e-5; padding is inert."""
    args = n_range_batch()
    res = batched(*args)
    assert np.all(np.isfinite(np.asarray(res.u)))
    assert float(res.diagnostics.kkt_residual.max()) < 1e-6
    assert bool(res.diagnostics.converged.all())
    active = np.asarray(res.diagnostics.active_pairs.sum(-1))
    assert np.all(active[np.array(N_RANGE) >= 4] >= 1) and active.sum() >= 10
    qps = _qps(args)
    u = np.asarray(res.u)
    rows = np.asarray(pair_condition(qps.rows, res.u))
    assert np.all(rows + np.asarray(res.slack)[:, None] >= -1e-7)
    assert np.all(np.abs(u) <= PARAMS.u_max + 1e-7)
    _check_against_osqp(args, res, atol=1e-5)
    # Absent slots output 0, and whatever they hold (here: on top of present agents) changes nothing.
    present = np.asarray(args[3])
    np.testing.assert_array_equal(u[~present], 0.0)
    rng = np.random.default_rng(0)
    garbage = [jnp.where(args[3][..., None], a, jnp.asarray(rng.normal(size=a.shape))) for a in (args[0], args[1])]
    garbage[1] = jnp.where(args[3][..., None], args[1], jnp.roll(args[1], 1, axis=1) * 1.001)
    gamma_garbage = jnp.where(args[3], args[2], -3.0)
    moved = batched(garbage[0], garbage[1], gamma_garbage, args[3], args[4])
    np.testing.assert_allclose(np.asarray(moved.u), u, atol=1e-9)
    # And the same scenes without the padding (scenes of at most 3 agents, solved at N = 3) agree.
    small = [a[:, :SMALL] for a in args]
    box = jnp.full((BATCH, SMALL, 2), PARAMS.u_max)
    res_small = batched_boxed(*small, -box, box)
    few = np.array(N_RANGE) <= SMALL
    np.testing.assert_allclose(np.asarray(res_small.u)[few], u[few, :SMALL], atol=1e-9)


def head_on(gamma, u_des=((0.0, 0.0), (0.0, 0.0))):
    """Two agents closing at 4 m/s, slightly offset; a third, absent slot (zeros)."""
    states = np.array([[0.0, 0.0, 2.0, 0.0], [4.0, 0.3, -2.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    u = np.zeros((SMALL, 2))
    u[:2] = u_des
    g = np.ones(SMALL)
    g[:2] = gamma
    return u, states, g, np.array([True, True, False]), np.full(SMALL, 0.5)


def three_agents(spread):
    states = np.array([[0.0, 0.0, 1.5, 0.2], [spread, 0.4, -1.5, 0.0], [0.5 * spread, spread, 0.1, -1.5]])
    u_des = np.array([[0.4, -0.2], [0.3, 0.5], [-0.6, 0.1]])
    return u_des, states, np.array([0.7, 0.3, 1.2]), np.ones(SMALL, bool), np.full(SMALL, 0.4)


def closed_form(u_des, states, gamma, params=PARAMS):
    """NOTES' one-active-pair closed form for the first two agents, with the slack as one more "agent" of weight
    beta2 and coefficient 1 (its quadratic cost makes eps = mu / beta2 > 0 whenever the constraint binds), the
    agents' weights normalised by their largest (resp_env.filter's scale-free objective).
    Written in jnp so that jax.grad gives the exact derivative."""
    qp, _ = build_qp(FilterInputs(u_des, states, gamma, jnp.array([True, True, False]), jnp.full(SMALL, 0.5)), params)
    weight = gamma[:2] + params.beta1
    w = weight / jnp.max(weight)
    u0 = gamma[:2, None] / weight[:, None] * u_des[:2]
    n = qp.rows.normal[0]
    a = jnp.stack([n, -n])  # row n.(u_1 - u_2) + h >= -eps, i.e. a . u + eps >= -h
    mu = (-qp.rows.h[0] - jnp.sum(a * u0)) / (jnp.sum(jnp.sum(a**2, 1) / w) + 1.0 / params.beta2)
    return u0 + mu * a / w[:, None], mu / params.beta2, mu


CLOSED_FORM = head_on([0.8, 0.3], [[0.5, 0.2], [-0.3, 0.1]])
SHARE_GAMMAS = (0.2, 0.5, 1.0, 3.0)


def small_batch():
    """The 3-slot scenes: closed form, four gammas of agent 0, the clamp, the clamp floor, a too-tight box."""
    scenes = [CLOSED_FORM] + [head_on([g0, 0.5]) for g0 in SHARE_GAMMAS]
    scenes += [head_on([-5.0, 0.5]), head_on([PARAMS.gamma_floor, 0.5])]
    # Closing at 2 m/s 0.2 m outside r: the row needs ~0.5 m/s^2 of braking, the box allows 0.05.
    tight = list(head_on([0.5, 0.5]))
    tight[1] = np.array([[0.0, 0.0, 1.0, 0.0], [1.3, 0.05, -1.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    scenes.append(tuple(tight))
    upper = np.full((BATCH, SMALL, 2), PARAMS.u_max)
    upper[-1] = 0.05
    return stack_scenes(scenes), jnp.asarray(upper)


def test_closed_form_shares_clamp_and_infeasible_box():
    args, upper = small_batch()
    res = batched_boxed(*args, -upper, upper)
    u = np.asarray(res.u)
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(np.asarray(res.slack)))
    assert not np.any(np.isnan(np.asarray(res.diagnostics.kkt_residual)))
    # Closed form (scene 0).
    expected, slack, mu = closed_form(*(a[0] for a in args[:3]))
    assert float(mu) > 0.0
    np.testing.assert_allclose(u[0, :2], np.asarray(expected), atol=1e-9)
    np.testing.assert_allclose(float(res.slack[0]), float(slack), atol=1e-11)
    assert bool(res.diagnostics.active_pairs[0, 0])
    # Raising gamma_0 lowers agent 0's share of the deviation (scenes 1-4); shares follow 1 / w_k.
    dev = np.linalg.norm(u[1:5, :2], axis=-1)
    shares = dev[:, 0] / dev.sum(-1)
    assert np.all(np.diff(shares) < 0)
    w = np.stack([np.array(SHARE_GAMMAS), np.full(4, 0.5)], -1) + PARAMS.beta1
    np.testing.assert_allclose(dev[:, 0] / dev[:, 1], w[:, 1] / w[:, 0], rtol=1e-7)
    # Convexity clamp (scenes 5, 6): reported, and equal to solving at the floor.
    clamped = np.asarray(res.diagnostics.gamma_clamped)
    assert clamped[5, 0] and not clamped[5, 1:].any() and not clamped[6].any()
    np.testing.assert_allclose(u[5], u[6], atol=1e-10)
    # Box too tight (scene 7): positive slack, box respected.
    assert float(res.slack[7]) > 1e-2
    assert np.all(np.abs(u[7]) <= 0.05 + 1e-7)


GRAD_WEIGHTS = np.random.default_rng(4).normal(size=(BATCH, SMALL, 2))


def gradient_batch():
    """Scenes 0-2 are finite-differenced: three agents with a binding pair, the same far apart (nothing binds),
    the two-agent closed form; scene 3 sits exactly at an active-set switch; the rest repeat scene 0."""
    switch = list(head_on([0.5, 0.5]))
    qp, _ = build_qp(FilterInputs(*(jnp.asarray(a) for a in switch)), PARAMS)
    n = np.asarray(qp.rows.normal[0])
    t = -float(qp.rows.h[0]) / (2.0 * np.sum(n * n))  # n.(u0_1 - u0_2) + h = 0 with u0_1 = t n, u0_2 = -t n
    w = 0.5 + PARAMS.beta1
    switch[0] = np.concatenate([np.stack([t * n * w / 0.5, -t * n * w / 0.5]), np.zeros((1, 2))])
    scenes = [three_agents(3.0), three_agents(30.0), CLOSED_FORM, tuple(switch)]
    scenes += [three_agents(3.0)] * (BATCH - len(scenes))
    return stack_scenes(scenes)


BOX = np.full((BATCH, SMALL, 2), PARAMS.u_max)


def batch_loss(u_des, states, gamma, present, radii):
    """Per-scene losses (B,) of the safe controls; scenes are independent, so grad of the sum is per scene."""
    return jnp.sum(_boxed(u_des, states, gamma, present, radii, -BOX, BOX).u * GRAD_WEIGHTS, axis=(1, 2))


batch_grad = jax.jit(jax.grad(lambda *a: jnp.sum(batch_loss(*a)), argnums=(0, 1, 2)))


def finite_differences(args, scenes, fd_step=1e-5):
    """Central differences of each scene's loss in u_des, states and gamma, all bumps pushed through the same
    jitted batch of 8 as the other small tests (no extra compilation)."""
    bumps = []  # (scene, argnum, flat index, sign)
    for b in scenes:
        for arg in range(3):
            for k in range(int(np.prod(args[arg].shape[1:]))):
                bumps += [(b, arg, k, 1.0), (b, arg, k, -1.0)]
    values = []
    for start in range(0, len(bumps), BATCH):
        chunk = bumps[start : start + BATCH]
        chunk = chunk + [chunk[-1]] * (BATCH - len(chunk))
        inputs = [np.asarray(a).copy() for a in args]
        for row, (b, arg, k, sign) in enumerate(chunk):
            for a in range(5):
                inputs[a][row] = np.asarray(args[a][b])
            flat = inputs[arg][row].reshape(-1)
            flat[k] += sign * fd_step
            inputs[arg][row] = flat.reshape(inputs[arg][row].shape)
        res = batched_boxed(*(jnp.asarray(v) for v in inputs), -BOX, BOX)
        weights = np.asarray(GRAD_WEIGHTS)[[b for b, _, _, _ in chunk]]
        values += list(np.sum(np.asarray(res.u) * weights, axis=(1, 2)))
    numeric = {}
    for (b, arg, k, sign), value in zip(bumps, values):
        numeric.setdefault((b, arg), {}).setdefault(k, {})[sign] = value
    return {
        key: np.array([(v[1.0] - v[-1.0]) / (2 * fd_step) for _, v in sorted(entries.items())])
        for key, entries in numeric.items()
    }


def test_gradients_exact_closed_form_finite_differences_and_switch():
    args = gradient_batch()
    res = batched_boxed(*args, -BOX, BOX)
    active = np.asarray(res.diagnostics.active_pairs.sum(-1))
    assert active[0] >= 1 and active[1] == 0 and active[2] == 1
    grads = batch_grad(*args)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    # Exact derivative of the closed form (scene 2): the implicit gradient must match it to round-off.
    closed = jax.grad(
        lambda u, s, g: jnp.sum(closed_form(u, s, g)[0] * GRAD_WEIGHTS[2, :2]), argnums=(0, 1, 2)
    )(*(a[2] for a in args[:3]))
    for ours, exact in zip(grads, closed):
        np.testing.assert_allclose(np.asarray(ours[2]), np.asarray(exact), rtol=1e-8, atol=1e-12)
    # Central differences, active and inactive constraints (away from switches).
    numeric = finite_differences(args, scenes=(0, 1, 2))
    for (b, arg), fd in numeric.items():
        np.testing.assert_allclose(np.asarray(grads[arg][b]).reshape(-1), fd, rtol=1e-5, atol=1e-8)
    assert float(jnp.max(jnp.abs(grads[1][0]))) > 1e-3  # the states matter when a constraint binds
    # At the switch (zero multiplier, zero slack) the gradient is one of the one-sided values: finite, bounded.
    assert float(max(jnp.max(jnp.abs(g[3])) for g in grads)) < 1e3


def test_vmap_matches_batched_and_unknown_solver():
    args, upper = small_batch()
    vmapped = jax.jit(jax.vmap(responsibility_filter, in_axes=(0, 0, 0, 0, 0, None, 0, 0)), static_argnums=5)
    np.testing.assert_allclose(
        np.asarray(vmapped(*args, PARAMS, -upper, upper).u),
        np.asarray(batched_boxed(*args, -upper, upper).u),
        atol=1e-9,
    )
    with pytest.raises(ValueError, match="unknown filter solver"):
        responsibility_filter(*(jnp.asarray(a) for a in head_on([1.0, 1.0])), FilterParams(solver="nope"))


# Slow marker (issue 33): the only float32 programs of this float64 module (batch 32 and its gradient, about 90 s);
# assertions unchanged.
@pytest.mark.slow
def test_float32_supported_tolerance():
    """float32 (resp_env.structured_qp docstring): KKT residual <= 1e-3 (hence converged), controls within 2e-2
    of OSQP's float64 solution, no NaN, in values and in gradients."""
    rng = np.random.default_rng(32)
    args = stack_scenes([random_scene(rng, 6, 6) for _ in range(4 * BATCH)], np.float32)
    res = batched(*args)
    assert res.u.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(res.u)))
    assert float(res.diagnostics.kkt_residual.max()) <= 1e-3
    assert bool(res.diagnostics.converged.all())
    assert int(res.diagnostics.active_pairs.sum()) >= 4 * BATCH
    _check_against_osqp(args, res, atol=2e-2)
    grads = jax.jit(jax.grad(lambda u, s, g: jnp.sum(batched_filter(u, s, g, *args[3:]).u ** 2), (0, 1, 2)))(*args[:3])
    for g in grads:
        assert g.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(g)))


def circle_swap(n_agents, radius=4.0):
    """Agents on a circle, each driving to the antipodal point: everyone meets in the middle."""
    angle = 2 * np.pi * np.arange(n_agents) / n_agents + 0.05
    pos = radius * np.stack([np.cos(angle), np.sin(angle)], -1)
    goal = -pos
    return jnp.asarray(np.concatenate([pos, np.zeros_like(pos)], -1)), jnp.asarray(goal)


def closed_loop(n_agents, n_steps, filtered):
    states, goal = circle_swap(n_agents)
    present = jnp.ones(n_agents, bool)
    radii = jnp.full(n_agents, 0.4)
    gamma = jnp.linspace(0.3, 1.5, n_agents)

    def body(x, _):
        to_goal = goal - x[:, :2]
        heading = jnp.arctan2(to_goal[:, 1], to_goal[:, 0])
        speed = jnp.minimum(1.5, jnp.linalg.norm(to_goal, axis=1))
        ctx = DesiredContext(speed, heading, jnp.zeros((n_agents, 2)), jnp.zeros(n_agents))
        u_des = jnp.clip(linear_feedback(x, ctx, gain=1.0), -PARAMS.u_max, PARAMS.u_max)
        u = responsibility_filter(u_des, x, gamma, present, radii, PARAMS).u if filtered else u_des
        nxt = step(x, u)
        ii, jj = pair_indices(n_agents)
        gap = jnp.linalg.norm(nxt[ii, :2] - nxt[jj, :2], axis=1) - (radii[ii] + radii[jj])
        return nxt, jnp.min(gap)

    final, gaps = jax.jit(lambda x: jax.lax.scan(body, x, None, length=n_steps))(states)
    return np.asarray(gaps), np.asarray(final), np.asarray(goal)


def test_closed_loop_short_six_agents():
    gaps, final, _ = closed_loop(6, 150, filtered=True)
    assert gaps.min() >= 0.0 and np.isfinite(final).all()
    unfiltered, _, _ = closed_loop(6, 150, filtered=False)
    assert unfiltered.min() < 0.0


@pytest.mark.slow
@pytest.mark.parametrize("n_agents", [2, 6])
def test_closed_loop_thousands_of_steps(n_agents):
    gaps, final, goal = closed_loop(n_agents, 3000, filtered=True)
    assert gaps.min() >= 0.0
    assert np.isfinite(final).all()
    unfiltered, _, _ = closed_loop(n_agents, 3000, filtered=False)
    assert unfiltered.min() < 0.0


@pytest.mark.slow
def test_twelve_agent_sweep_matches_osqp():
    rng = np.random.default_rng(1212)
    args = stack_scenes([random_scene(rng, N_MAX, N_MAX) for _ in range(4 * BATCH)])
    res = batched(*args)
    assert float(res.diagnostics.kkt_residual.max()) < 1e-6
    assert int(res.diagnostics.active_pairs.sum()) >= 4 * BATCH
    _check_against_osqp(args, res, atol=1e-5)
