"""Property suite: the filter against an independent float64 solver (Clarabel + exact polish,
``tests/filter_reference.py``) on the issue's hard distribution and adversarial scenes, in float64 and float32.

Properties for every scene: outputs finite and inside the box (the safe fallback included); where
``converged``: controls within 1e-5 of the reference (float64) or 2e-2 (float32), slack likewise; the share of
scenes still flagged after the re-solve at most 1% on the hard distribution. The default suite runs one padded
12-slot batch (N = 2..12 embedded by padding) and the adversarial batch; N = 16 and 24 with 500 scenes each are
marked slow.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from filter_reference import hard_scene, reference_solution, stack

from resp_env import FilterParams, batched_filter

X64 = True  # float64 for this module (tests/conftest.py); float32 runs from float32 inputs
PARAMS = FilterParams()
ACCURACY = {jnp.float64: 1e-5, jnp.float32: 2e-2}
solve = jax.jit(batched_filter, static_argnums=5)


def _check(scenes, res, dtype, lower=None, upper=None, max_flagged=0.01):
    u = np.asarray(res.u, np.float64)
    slack = np.asarray(res.slack, np.float64)
    converged = np.asarray(res.diagnostics.converged)
    fallback = np.asarray(res.diagnostics.fallback)
    assert np.all(np.isfinite(u)) and np.all(np.isfinite(slack))
    lo = -PARAMS.u_max if lower is None else np.asarray(lower)
    hi = PARAMS.u_max if upper is None else np.asarray(upper)
    inside = (u >= np.minimum(lo, hi) - 1e-6) & (u <= np.maximum(hi, lo) + 1e-6)
    present = np.stack([scene[3] for scene in scenes])
    assert np.all(inside[present])
    np.testing.assert_array_equal(u[~present], 0.0)  # absent slots are inert
    np.testing.assert_array_equal(fallback, ~converged)
    atol = ACCURACY[dtype]
    errors = []
    for b, scene in enumerate(scenes):
        box = {} if lower is None else {"lower": lower[b], "upper": upper[b]}
        ref = reference_solution(*scene, PARAMS, **box)
        if ref is None:
            assert not converged[b], f"scene {b}: infeasible QP reported converged"
            continue
        u_ref, slack_ref = ref
        error = np.abs(u[b] - u_ref).max()
        errors.append(error)
        if converged[b]:
            assert error <= atol, f"scene {b}: converged but |u - u_ref| = {error:.2e}"
            assert abs(slack[b] - slack_ref) <= atol * (1.0 + slack_ref), f"scene {b}: slack {slack[b]} vs {slack_ref}"
    assert np.mean(~converged) <= max_flagged, f"{np.sum(~converged)} of {len(scenes)} scenes flagged"
    return np.array(errors)


def _hard_batch(n_scenes, n_slots, sizes, seed):
    rng = np.random.default_rng(seed)
    return [hard_scene(rng, sizes[b % len(sizes)], n_slots) for b in range(n_scenes)]


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_hard_distribution_padded_n2_to_n12(dtype):
    scenes = _hard_batch(96, 12, (2, 3, 4, 6, 8, 10, 12, 12), seed=11)
    res = solve(*stack(scenes, dtype), PARAMS)
    assert res.u.dtype == dtype
    errors = _check(scenes, res, dtype)
    assert errors.size == len(scenes)


def test_resolve_does_not_depend_on_chunk_mates():
    """The re-solve gathers failing scenes 16 at a time; reversing the batch changes every scene's chunk-mates
    (and whether its chunk runs the cold start) but not its result (same compiled function as above)."""
    scenes = _hard_batch(96, 12, (2, 3, 4, 6, 8, 10, 12, 12), seed=11)
    args = stack(scenes, jnp.float32)
    forward = solve(*args, PARAMS)
    backward = solve(*(a[::-1] for a in args), PARAMS)
    resolved = np.asarray(forward.diagnostics.resolved)
    assert resolved.sum() > 16  # several chunks
    np.testing.assert_array_equal(resolved, np.asarray(backward.diagnostics.resolved)[::-1])
    np.testing.assert_allclose(np.asarray(forward.u), np.asarray(backward.u)[::-1], rtol=0, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("n_agents", [16, 24])
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_hard_distribution_large_n(n_agents, dtype):
    scenes = _hard_batch(500, n_agents, (n_agents,), seed=n_agents)
    _check(scenes, solve(*stack(scenes, dtype), PARAMS), dtype)


def _scene(states, u_des, gamma, present=None, radii=0.4, n_slots=4):
    states, u_des = np.asarray(states, np.float64), np.asarray(u_des, np.float64)
    n = len(states)
    out_states, out_u = np.zeros((n_slots, 4)), np.zeros((n_slots, 2))
    out_states[:n], out_u[:n] = states, u_des
    out_gamma = np.ones(n_slots)
    out_gamma[:n] = gamma
    out_present = np.arange(n_slots) < n if present is None else np.asarray(present)
    return out_u, out_states, out_gamma, out_present, np.full(n_slots, radii)


HEAD_ON = [[0.0, 0.0, 2.0, 0.0], [4.0, 0.3, -2.0, 0.0]]
U2 = [[0.5, 0.2], [-0.3, 0.1]]


def adversarial_scenes():
    """``(name, scene, lower, upper)`` of the issue's adversarial cases (4 slots, boxes per scene)."""
    box = np.full((4, 2), PARAMS.u_max)
    cases = [
        ("coincident", _scene([[0, 0, 2, 0], [0, 0, 2, 0]], U2, [1, 1]), -box, box),
        ("overlapping", _scene([[0, 0, 1, 0], [0.3, 0.1, -1, 0]], U2, [1, 2]), -box, box),
        ("1e4 m apart", _scene([[0, 0, 2, 0], [1e4, 0.3, -2, 0]], U2, [1, 1]), -box, box),
        ("100 m/s from 150 m", _scene([[0, 0, 100, 0], [150, 0.5, -100, 0], [0, 3, 100, 0], [150, 3.5, -100, 0]],
                                      np.zeros((4, 2)), [1, 1, 1, 1]), -box, box),
        ("gamma 1e-4", _scene(HEAD_ON, U2, [1e-4, 1e-4]), -box, box),
        ("gamma 1e4", _scene(HEAD_ON, U2, [1e4, 1e4]), -box, box),
        ("gamma mixed", _scene(HEAD_ON + [[2, 3, 0, -1]], U2 + [[0, 1]], [1e4, 1e-4, -0.09]), -box, box),
        ("at the floor", _scene(HEAD_ON, U2, [PARAMS.gamma_floor, 1]), -box, box),
        ("below the floor", _scene(HEAD_ON, U2, [-5.0, 1]), -box, box),
        ("padded on top", _scene(HEAD_ON + HEAD_ON, U2 + U2, [1, 1, -3, 7], present=[True, True, False, False]),
         -box, box),
        ("all absent", _scene(HEAD_ON, U2, [1, 1], present=[False] * 4), -box, box),
        ("u_des 1e3", _scene(HEAD_ON, [[1e3, 0], [-1e3, 0]], [1, 1]), -box, box),
        ("tiny box", _scene(HEAD_ON, U2, [1, 1]), -box * 2e-4, box * 2e-4),
        ("box excluding 0", _scene(HEAD_ON, U2, [1e4, 1]), box * 0.2, box * 0.2 + 1e-3),
        ("empty box", _scene(HEAD_ON, U2, [1, 1]), box * 0.2, box * 0.1),
    ]
    return cases


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_adversarial_scenes(dtype):
    cases = adversarial_scenes()
    scenes = [c[1] for c in cases]
    lower = np.stack([c[2] for c in cases])
    upper = np.stack([c[3] for c in cases])
    args = stack(scenes, dtype)
    res = solve(*args, PARAMS, jnp.asarray(lower, dtype), jnp.asarray(upper, dtype))
    names = [c[0] for c in cases]
    converged = dict(zip(names, np.asarray(res.diagnostics.converged).tolist()))
    # Every case with a solution must be solved (no false alarm); only the empty box has none.
    assert [n for n, ok in converged.items() if not ok] == ["empty box"]
    _check(scenes, res, dtype, lower, upper, max_flagged=1.0)
    slack = dict(zip(names, np.asarray(res.slack, np.float64).tolist()))
    assert abs(slack["coincident"] - 361.25) < 1e-3 * 361.25  # the exact slack (issue 11, case 4)
    u = np.asarray(res.u, np.float64)
    np.testing.assert_array_equal(u[names.index("all absent")], 0.0)


def test_adversarial_scenes_dense_path(monkeypatch):
    """The dense kernel (gathers, segment sums, batched LAPACK Cholesky: what N > ``UNROLL_MAX_AGENTS`` runs) on
    the adversarial cases, float64, against the reference: the same properties as the unrolled kernel."""
    import resp_env.structured_qp as sq

    monkeypatch.setattr(sq, "UNROLL_MAX_AGENTS", 0)
    cases = adversarial_scenes()
    scenes = [c[1] for c in cases]
    lower = np.stack([c[2] for c in cases])
    upper = np.stack([c[3] for c in cases])
    res = jax.jit(batched_filter, static_argnums=5)(*stack(scenes, jnp.float64), PARAMS, jnp.asarray(lower),
                                                    jnp.asarray(upper))
    names = [c[0] for c in cases]
    assert [n for n, ok in zip(names, np.asarray(res.diagnostics.converged).tolist()) if not ok] == ["empty box"]
    _check(scenes, res, jnp.float64, lower, upper, max_flagged=1.0)


def test_issue_18_repro_converges_to_the_reference():
    """Issue 18 item 2: gamma 1e-4 beside 1e4 with u_des 1e3. The weak agents' rows bind with multipliers ~1e-4
    beside ~1e5; the re-solve's gap-guessed polish finds that active set (it fell back before)."""
    u_des = [[1e3, -1e3], [-1e3, 1e3], [1e3, 1e3], [0, -1e3]]
    states = [[0, 0, 100, 0], [150, 0.3, -100, 0], [1.5, 3, 0, -1.5], [1.55, 3, 0.2, 1.2]]
    scene = _scene(states, u_des, [1e-4, 1e4, 1e-4, 1e4])
    u_ref, slack_ref = reference_solution(*scene, PARAMS)
    res = solve(*stack([scene], jnp.float64), PARAMS)
    assert bool(res.diagnostics.converged[0]) and not bool(res.diagnostics.fallback[0])
    assert np.abs(np.asarray(res.u[0]) - u_ref).max() <= 1e-5
    assert abs(float(res.slack[0]) - slack_ref) <= 1e-5 * slack_ref
