"""``resp_env.filter.binding_pairs``, the one measurement of binding outside the filter, agrees with the filter's
own active rows for every CBF kind (paths passed, so the ``conflict_point`` kind is measured on its crossing rows,
not its braking backstop). Two-agent scenes: one row, so "violated at the unconstrained optimum" and "active at the
solution" are the same statement; scenes within 1e-2 of the boundary are left out (the filter's active test is
within 1e-3, float32)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resp_env.cbf import CBFParams
from resp_env.filter import FilterInputs, FilterParams, binding_pairs, build_qp, pair_values, responsibility_filter
from resp_env.names import CBF_KINDS

# Each kind compiles its own two-agent filter (~15 s on 2 cores): the default suite checks the kind the helper
# exists for (its rows need the paths), the slow run every other kind.
KINDS = [kind if kind == "conflict_point" else pytest.param(kind, marks=pytest.mark.slow) for kind in CBF_KINDS]


def _scenes(n=96, seed=0):
    """Two agents heading for a common point (random headings, 3-25 m out, 1-8 m/s) on straight paths through it,
    random desired controls and gammas."""
    rng = np.random.default_rng(seed)
    heading = rng.uniform(0, 2 * np.pi, (n, 2))
    direction = np.stack([np.cos(heading), np.sin(heading)], -1)
    to_point = rng.uniform(3.0, 25.0, (n, 2, 1))
    position = -direction * to_point
    speed = rng.uniform(1.0, 8.0, (n, 2, 1))
    states = np.concatenate([position, direction * speed], -1)
    paths = position[:, :, None, :] + direction[:, :, None, :] * np.array([0.0, 30.0, 60.0, 90.0])[:, None]
    u_des = rng.uniform(-3.0, 3.0, (n, 2, 2))
    gamma = 10 ** rng.uniform(-1, 2, (n, 2))
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return f32(u_des), f32(states), f32(gamma), f32(paths)


@pytest.mark.parametrize("kind", KINDS)
def test_binding_pairs_is_the_filters_active_row(kind):
    params = FilterParams(cbf=CBFParams(kind=kind))
    u_des, states, gamma, paths = _scenes()
    present, radii = jnp.ones(2, bool), jnp.full(2, 1.0)

    @jax.jit
    def both(u_des, states, gamma, paths):
        def one(u, s, g, p):
            result = responsibility_filter(u, s, g, present, radii, params, paths=p)
            binds = binding_pairs(FilterInputs(u, s, g, present, radii, paths=p), params)
            qp, _ = build_qp(FilterInputs(u, s, g, present, radii, paths=p), params)
            u0 = jnp.clip(-qp.linear[:-1] / qp.hess_diag[:-1], qp.lower.reshape(-1), qp.upper.reshape(-1))
            return binds[0], result.diagnostics.active_pairs[0], pair_values(qp, u0.reshape(-1, 2))[0], \
                result.diagnostics.converged

        return jax.vmap(one)(u_des, states, gamma, paths)

    binds, active, value, converged = (np.asarray(x) for x in both(u_des, states, gamma, paths))
    clear = np.abs(value) > 1e-2
    assert converged.all()
    assert 10 <= binds[clear].sum() <= clear.sum() - 10, (kind, binds[clear].sum(), clear.sum())  # both cases
    np.testing.assert_array_equal(binds[clear], active[clear])
