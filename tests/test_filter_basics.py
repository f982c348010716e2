"""The dense qpax reference solver on the two-agent, one-active-pair closed form (test_filter.py covers the
structured default)."""

import jax
import jax.numpy as jnp
import numpy as np

from resp_env import FilterParams, responsibility_filter

X64 = True  # float64 for this module (tests/conftest.py)


def test_qpax_reference_matches_closed_form_and_inverse_weight_shares():
    params = FilterParams(solver="qpax")
    states = jnp.array([[0.0, 0.0, 2.0, 0.0], [4.0, 0.3, -2.0, 0.0]])
    gamma = jnp.array([0.8, 0.3])
    u_des = jnp.array([[0.5, 0.2], [-0.3, 0.1]])
    present, radii = jnp.ones(2, bool), jnp.full(2, 0.5)
    solve = jax.jit(responsibility_filter, static_argnums=5)
    res = solve(u_des, states, gamma, present, radii, params)
    structured = solve(u_des, states, gamma, present, radii, FilterParams())
    np.testing.assert_allclose(np.asarray(res.u), np.asarray(structured.u), atol=1e-6)
    assert bool(res.diagnostics.active_pairs[0]) and float(res.slack) > 0.0
    # Each agent's correction from the unconstrained optimum is proportional to 1 / w_k (NOTES closed form).
    w = np.asarray(gamma) + params.beta1
    correction = np.asarray(res.u) - np.asarray(gamma)[:, None] / w[:, None] * np.asarray(u_des)
    ratio = np.linalg.norm(correction[0]) / np.linalg.norm(correction[1])
    np.testing.assert_allclose(ratio, w[1] / w[0], rtol=1e-5)


def test_along_track_objective_keeps_the_lateral_desired_control_and_shares_rows_by_the_same_weights():
    """``objective="along_track"`` (resp_env.filter module docstring): with no binding row the part of u_des across
    the velocity is kept whatever gamma and only the part along it is scaled by gamma / (gamma + beta1); at a
    binding row qpax and the structured solver agree and the correction from that optimum is shared as 1 / w, as
    under the paper's objective; the gradient through the velocity-dependent reference matches finite differences.
    One program per solver: the four scenes are one batch (scenes 0-1 far apart, 2-3 the binding pair)."""
    from resp_env import batched_filter
    from resp_env.filter import ALONG_TRACK_REFERENCE_SPEED, unconstrained_optimum

    params = FilterParams(objective="along_track")
    far = jnp.array([[0.0, 0.0, 5.0, 0.0], [0.0, 40.0, 0.0, -5.0]])
    near = jnp.array([[0.0, 0.0, 2.0, 0.0], [4.0, 0.3, -2.0, 0.0]])
    states = jnp.stack([far, far, near, near])
    gamma = jnp.array([[0.01, 100.0], [100.0, 0.01], [0.8, 0.3], [0.3, 0.8]])
    u_des = jnp.broadcast_to(jnp.array([[0.5, 0.8], [0.6, -0.3]]), (4, 2, 2))
    present, radii = jnp.ones((4, 2), bool), jnp.full((4, 2), 0.5)
    solve = jax.jit(batched_filter, static_argnums=5)
    res = solve(u_des, states, gamma, present, radii, params)
    assert bool(np.all(res.diagnostics.converged))
    u = np.asarray(res.u)
    # Far apart: agent 0 drives along +x (lateral = y), agent 1 along -y (lateral = x); the lateral part is kept
    # within the speed fade |v|^2 / (|v|^2 + v_ref^2), whatever gamma (0.01 or 100).
    fade = 25.0 / (25.0 + ALONG_TRACK_REFERENCE_SPEED**2)
    for scene in (0, 1):
        assert not bool(res.diagnostics.active_pairs[scene].any())
        g = np.asarray(gamma[scene])
        np.testing.assert_allclose([u[scene, 0, 1], u[scene, 1, 0]], [0.8, 0.6], rtol=1 - fade + 1e-9)
        np.testing.assert_allclose([u[scene, 0, 0], u[scene, 1, 1]], g / (g + params.beta1) * np.array([0.5, -0.3]),
                                   rtol=1e-9)
    # The binding pair: the reference solver agrees, and the correction from u0 is shared as 1 / w.
    reference = solve(u_des, states, gamma, present, radii, FilterParams(objective="along_track", solver="qpax"))
    np.testing.assert_allclose(u[2:], np.asarray(reference.u)[2:], atol=1e-6)
    for scene in (2, 3):
        assert bool(res.diagnostics.active_pairs[scene][0])
        u0 = np.asarray(unconstrained_optimum(u_des[scene], states[scene], gamma[scene], params))
        w = np.asarray(gamma[scene]) + params.beta1
        correction = np.linalg.norm(u[scene] - u0, axis=-1)
        np.testing.assert_allclose(correction[0] / correction[1], w[1] / w[0], rtol=1e-5)

    # Gradient in the velocities (through the reference and the rows) against central differences.
    def loss(velocity):
        s = near.at[:, 2:].set(velocity)
        return jnp.sum(responsibility_filter(u_des[0], s, gamma[2], present[0], radii[0], params=params).u ** 2)

    v0 = near[:, 2:]
    step = 1e-6
    shifts = step * jnp.eye(4).reshape(4, 2, 2)
    grad, losses = jax.jit(lambda v: (jax.grad(loss)(v), jax.vmap(loss)(v + jnp.concatenate([shifts, -shifts]))))(v0)
    fd = (np.asarray(losses[:4]) - np.asarray(losses[4:])) / (2 * step)
    np.testing.assert_allclose(np.asarray(grad).reshape(-1), fd, rtol=1e-4, atol=1e-7)
