"""The responsibility filter against KKT conditions, OSQP, closed forms and finite differences (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
from scipy import sparse

from resp_env import FilterParams, batched_filter, build_qp, dense_inequalities, kkt_residual, responsibility_filter
from resp_env.cbf import pair_indices
from resp_env.desired import DesiredContext, linear_feedback
from resp_env.dynamics import step

jax.config.update("jax_enable_x64", True)

PARAMS = FilterParams()
BATCH = 8
batched = jax.jit(batched_filter)
single = jax.jit(responsibility_filter)


def random_scenes(seed, batch, n_agents, dtype=np.float64):
    """Agents heading towards the centre of a box sized so that several pair constraints bind."""
    rng = np.random.default_rng(seed)
    spread = 1.5 * np.sqrt(n_agents)
    pos = rng.uniform(-spread, spread, (batch, n_agents, 2))
    vel = -0.5 * pos + rng.normal(0.0, 0.5, (batch, n_agents, 2))
    states = jnp.asarray(np.concatenate([pos, vel], -1), dtype)
    u_des = jnp.asarray(rng.normal(0.0, 1.5, (batch, n_agents, 2)), dtype)
    gamma = jnp.asarray(rng.uniform(0.05, 2.0, (batch, n_agents)), dtype)
    present = jnp.ones((batch, n_agents), bool)
    radii = jnp.full((batch, n_agents), 0.3, dtype)
    return u_des, states, gamma, present, radii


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
        polish=True,
        verbose=False,
    )
    return solver.solve().x


def _qps(args):
    return jax.vmap(lambda u, s, g, p, r: build_qp(u, s, g, p, r, PARAMS))(*args)[0]


@pytest.mark.parametrize("n_agents", [2, 7])
def test_random_scenes_kkt_feasibility_and_osqp(n_agents):
    args = random_scenes(n_agents, BATCH, n_agents)
    res = batched(*args)
    qps = _qps(args)
    n_pairs = n_agents * (n_agents - 1) // 2
    assert np.all(np.isfinite(res.u))
    assert int(res.diagnostics.active_pairs.sum()) >= (1 if n_agents == 2 else BATCH)
    assert float(res.diagnostics.kkt_residual.max()) < 1e-6
    assert bool(res.diagnostics.converged.all())
    ii, jj = pair_indices(n_agents)
    for b in range(BATCH):
        qp = jax.tree_util.tree_map(lambda v: v[b], qps)
        u = np.asarray(res.u[b])
        rows = np.sum(np.asarray(qp.rows.normal) * (u[ii] - u[jj]), -1) + np.asarray(qp.rows.h)
        assert np.all(rows + float(res.slack[b]) >= -1e-7)
        assert np.all(np.abs(u) <= PARAMS.u_max + 1e-7)
        x_ref = osqp_solution(qp)
        np.testing.assert_allclose(u.reshape(-1), x_ref[:-1], atol=1e-4)
        np.testing.assert_allclose(float(res.slack[b]), x_ref[-1], atol=1e-4)
    assert n_pairs == res.diagnostics.active_pairs.shape[-1]


@pytest.mark.slow
def test_random_scenes_twelve_agents_match_osqp():
    args = random_scenes(12, BATCH, 12)
    res = batched(*args)
    qps = _qps(args)
    assert float(res.diagnostics.kkt_residual.max()) < 1e-6
    for b in range(BATCH):
        x_ref = osqp_solution(jax.tree_util.tree_map(lambda v: v[b], qps))
        np.testing.assert_allclose(np.asarray(res.u[b]).reshape(-1), x_ref[:-1], atol=1e-4)


def test_float32_tolerance_against_float64():
    """The supported float32 accuracy (structured_qp docstring): controls within 2e-2 of float64, no NaN."""
    args = random_scenes(7, BATCH, 7)
    ref = batched(*args)
    args32 = [a.astype(jnp.float32) if a.dtype == jnp.float64 else a for a in args]
    res = batched(*args32)
    assert res.u.dtype == jnp.float32
    assert np.all(np.isfinite(res.u))
    assert float(jnp.max(jnp.abs(res.u - ref.u))) < 2e-2
    assert float(res.diagnostics.kkt_residual.max()) < 5e-2


def head_on(gamma, dtype=np.float64):
    states = jnp.array([[0.0, 0.0, 2.0, 0.0], [4.0, 0.3, -2.0, 0.0]], dtype)
    return jnp.zeros((2, 2), dtype), states, jnp.asarray(gamma, dtype), jnp.ones(2, bool), jnp.full(2, 0.5, dtype)


@pytest.mark.parametrize("solver", ["structured", "qpax"])
def test_two_agent_closed_form(solver):
    params = FilterParams(solver=solver)
    u_des = jnp.array([[0.5, 0.2], [-0.3, 0.1]])
    _, states, gamma, present, radii = head_on([0.8, 0.3])
    res = jax.jit(responsibility_filter, static_argnums=5)(u_des, states, gamma, present, radii, params)
    qp, _ = build_qp(u_des, states, gamma, present, radii, params)
    w = np.asarray(gamma) + params.beta1
    u0 = np.asarray(gamma)[:, None] / w[:, None] * np.asarray(u_des)
    n = np.asarray(qp.rows.normal[0])
    a = np.stack([n, -n])  # row n.(u_1 - u_2) + h >= 0, i.e. a . u >= -h
    c = -float(qp.rows.h[0])
    # NOTES' closed form, with the slack as one more "agent" of weight beta2 and coefficient 1 (its quadratic
    # cost makes eps = mu / beta2 > 0 whenever the constraint binds).
    mu = max(0.0, (c - np.sum(a * u0)) / (np.sum(np.sum(a**2, 1) / w) + 1.0 / params.beta2))
    assert mu > 0.0  # the constraint binds
    expected = u0 + mu * a / w[:, None]
    np.testing.assert_allclose(np.asarray(res.u), expected, atol=1e-6)
    np.testing.assert_allclose(float(res.slack), mu / params.beta2, atol=1e-8)
    assert bool(res.diagnostics.active_pairs[0])


def test_raising_gamma_lowers_share():
    shares = []
    for g0 in [0.2, 0.5, 1.0, 3.0]:
        res = single(*head_on([g0, 0.5]))
        dev = np.linalg.norm(np.asarray(res.u), axis=1)
        shares.append(dev[0] / dev.sum())
    assert np.all(np.diff(shares) < 0)


def _fd_check(scene, weights, fd_step=1e-5, rtol=1e-3, atol=1e-4):
    u_des, states, gamma, present, radii = scene

    def loss(u_des, states, gamma):
        return jnp.sum(responsibility_filter(u_des, states, gamma, present, radii, PARAMS).u * weights)

    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(u_des, states, gamma)
    loss_jit = jax.jit(loss)
    base = (u_des, states, gamma)
    for arg, grad in enumerate(grads):
        flat = np.asarray(base[arg]).reshape(-1)
        numeric = np.zeros_like(flat)
        for k in range(flat.size):
            bumped = []
            for sign in (1.0, -1.0):
                v = flat.copy()
                v[k] += sign * fd_step
                args = list(base)
                args[arg] = jnp.asarray(v.reshape(np.shape(base[arg])))
                bumped.append(float(loss_jit(*args)))
            numeric[k] = (bumped[0] - bumped[1]) / (2 * fd_step)
        np.testing.assert_allclose(np.asarray(grad).reshape(-1), numeric, rtol=rtol, atol=atol)
    return grads


def three_agents(spread):
    states = jnp.array([[0.0, 0.0, 1.5, 0.2], [spread, 0.4, -1.5, 0.0], [0.5 * spread, spread, 0.1, -1.5]])
    u_des = jnp.array([[0.4, -0.2], [0.3, 0.5], [-0.6, 0.1]])
    return u_des, states, jnp.array([0.7, 0.3, 1.2]), jnp.ones(3, bool), jnp.full(3, 0.4)


def test_gradients_match_finite_differences_active_and_inactive():
    weights = jnp.array([[1.0, -0.5], [0.3, 0.8], [-0.7, 0.2]])
    active = three_agents(3.0)
    res = single(*active)
    assert int(res.diagnostics.active_pairs.sum()) >= 1
    grads = _fd_check(active, weights)
    assert float(jnp.max(jnp.abs(grads[1]))) > 1e-3  # the states matter when a constraint binds
    inactive = three_agents(30.0)
    assert int(single(*inactive).diagnostics.active_pairs.sum()) == 0
    _fd_check(inactive, weights)


def test_gradients_finite_and_bounded_near_switching_point():
    """A constraint exactly at the switch (zero multiplier, zero slack) gives a finite, bounded gradient."""
    u_des, states, gamma, present, radii = head_on([0.5, 0.5])
    qp, _ = build_qp(u_des, states, gamma, present, radii, PARAMS)
    # Shift u_des along the pair normal so that the unconstrained optimum sits exactly on the constraint.
    n = qp.rows.normal[0]
    w = gamma + PARAMS.beta1
    t = -qp.rows.h[0] / (2.0 * jnp.sum(n * n))  # n.(u0_1 - u0_2) + h = 0 with u0_1 = t n, u0_2 = -t n
    u_switch = jnp.stack([t * n * w[0] / gamma[0], -t * n * w[1] / gamma[1]])
    grad = jax.grad(lambda g: jnp.sum(responsibility_filter(u_switch, states, g, present, radii, PARAMS).u))(gamma)
    assert np.all(np.isfinite(grad))
    assert float(jnp.max(jnp.abs(grad))) < 1e3


def test_padding_invariance():
    u_des, states, gamma, present, radii = random_scenes(3, BATCH, 7)
    present = present.at[:, 4:].set(False)
    res = batched(u_des, states, gamma, present, radii)
    small = batched(u_des[:, :4], states[:, :4], gamma[:, :4], present[:, :4], radii[:, :4])
    np.testing.assert_allclose(np.asarray(res.u[:, :4]), np.asarray(small.u), atol=1e-7)
    np.testing.assert_array_equal(np.asarray(res.u[:, 4:]), 0.0)
    # Whatever the absent slots hold (here: on top of present agents), the present agents do not see it.
    garbage = states.at[:, 4:].set(states[:, :3] * 1.001)
    np.testing.assert_allclose(
        np.asarray(batched(u_des, garbage, gamma, present, radii).u[:, :4]), np.asarray(small.u), atol=1e-7
    )


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_infeasible_box_gives_positive_slack(dtype):
    params = FilterParams(u_max=0.05)
    scene = head_on([0.5, 0.5], dtype)
    # Closing at 2 m/s 0.2 m outside r: the row needs ~0.5 m/s^2 of braking, the box allows 0.05.
    states = jnp.array([[0.0, 0.0, 1.0, 0.0], [1.3, 0.05, -1.0, 0.0]], dtype)
    res = jax.jit(responsibility_filter, static_argnums=5)(scene[0], states, *scene[2:], params)
    assert np.all(np.isfinite(np.asarray(res.u))) and np.isfinite(float(res.slack))
    assert float(res.slack) > 1e-2
    assert np.all(np.abs(np.asarray(res.u)) <= 0.05 + 1e-4)
    assert not np.isnan(float(res.diagnostics.kkt_residual))


def test_convexity_clamp_is_reported():
    scene = list(head_on([-5.0, 0.5]))
    res = single(*scene)
    assert bool(res.diagnostics.gamma_clamped[0]) and not bool(res.diagnostics.gamma_clamped[1])
    scene[2] = jnp.array([PARAMS.gamma_floor, 0.5])
    at_floor = single(*scene)
    np.testing.assert_allclose(np.asarray(res.u), np.asarray(at_floor.u), atol=1e-10)
    assert not bool(at_floor.diagnostics.gamma_clamped.any())


def test_vmap_matches_batched_and_unknown_solver():
    args = random_scenes(5, BATCH, 4)
    vmapped = jax.jit(jax.vmap(responsibility_filter))(*args)
    np.testing.assert_allclose(np.asarray(vmapped.u), np.asarray(batched(*args).u), atol=1e-9)
    with pytest.raises(ValueError, match="unknown filter solver"):
        responsibility_filter(*head_on([1.0, 1.0]), FilterParams(solver="nope"))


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


@pytest.mark.parametrize("n_agents", [2, 6])
def test_closed_loop_short(n_agents):
    gaps, final, goal = closed_loop(n_agents, 150, filtered=True)
    assert gaps.min() >= 0.0
    unfiltered, _, _ = closed_loop(n_agents, 150, filtered=False)
    assert unfiltered.min() < 0.0


@pytest.mark.slow
@pytest.mark.parametrize("n_agents", [2, 6])
def test_closed_loop_thousands_of_steps(n_agents):
    gaps, final, goal = closed_loop(n_agents, 3000, filtered=True)
    assert gaps.min() >= 0.0
    assert np.isfinite(final).all()
    unfiltered, _, _ = closed_loop(n_agents, 3000, filtered=False)
    assert unfiltered.min() < 0.0
