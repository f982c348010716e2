"""The ``conflict_point`` CBF kind (resp_env.conflict_point): path geometry, rows (A: crossing, B: following)
against JVPs of independently written barriers, the order rule, the braking backstop. float64 (tolerances 1e-9
relative on the JVP identities)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resp_env.cbf import CBFParams, pair_indices, pair_rows
from resp_env.conflict_point import (
    RELATION_CROSSING, RELATION_FOLLOWING, RELATION_NONE, choose_passer, conflict_point_rows, project, segments)

X64 = True
PARAMS = CBFParams(kind="conflict_point", margin=0.2)
BETA1 = 0.1
_ROWS = jax.jit(conflict_point_rows, static_argnames="params")  # one compile per shape and params


def _straight(start, direction, length=60.0, w=4):
    """A straight path of ``w`` waypoints from ``start`` along unit ``direction`` (the last waypoints repeated:
    zero-length padding is skipped)."""
    start, direction = np.asarray(start, float), np.asarray(direction, float)
    pts = [start, start + direction * length / 2, start + direction * length]
    pts += [pts[-1]] * (w - len(pts))
    return np.stack(pts)


def _rows(states, paths, gamma, u_des, params=PARAMS, radii=1.0, mask=None):
    states = jnp.asarray(states, jnp.float64)
    n = states.shape[0]
    paths = jnp.asarray(paths, jnp.float64)
    mask = jnp.ones(paths.shape[:2], bool) if mask is None else jnp.asarray(mask)
    gamma = jnp.asarray(gamma, jnp.float64)
    return _ROWS(states, jnp.full(n, radii), params, paths, mask, gamma + BETA1)


def _crossing_scene(s=(20.0, 20.0), v=(4.0, 4.0)):
    """Agent 0 heading +x along y = 0 and agent 1 heading +y along x = 0, ``s`` m before the crossing at 0."""
    states = np.array([[-s[0], 0.0, v[0], 0.0], [0.0, -s[1], 0.0, v[1]]])
    paths = np.stack([_straight([-40.0, 0.0], [1, 0], 80), _straight([0.0, -40.0], [0, 1], 80)])
    u_des = np.array([[1.0, 0.0], [0.0, 1.0]])
    return states, paths, u_des


def test_projection_arc_length_and_padding():
    path = jnp.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [10.0, 10.0]])
    seg = segments(path, jnp.ones(4, bool))
    arc, tangent, lateral, has = project(jnp.array([10.5, 4.0]), seg)
    np.testing.assert_allclose([float(arc), float(lateral)], [14.0, 0.5], rtol=1e-12)
    np.testing.assert_allclose(tangent, [0.0, 1.0])
    assert bool(has)
    _, _, _, has = project(jnp.array([1.0, 1.0]), segments(path, jnp.array([True, False, False, False])))
    assert not bool(has)


def _u_jvp_affine(hdot_fn, n_u):
    """``hdot(u)`` affine in ``u (n_u,)``: its coefficient vector and constant (exact: JAX linearises)."""
    zero = jnp.zeros(n_u)
    return jax.grad(hdot_fn)(zero), hdot_fn(zero)


def _check_row(row_fn, exact_fn, rng):
    """``row_fn(u)`` (the module's normalised row) equals ``exact_fn(u) / k`` for one k > 0 and every u, and
    ``k`` is the normalisation ``sqrt((|c_i|^2 + |c_j|^2) / 2)`` of the exact row."""
    coef, const = _u_jvp_affine(exact_fn, 4)
    k = float(jnp.sqrt(jnp.sum(coef**2) / 2))
    for _ in range(5):
        u = jnp.asarray(rng.normal(0, 2, 4))
        np.testing.assert_allclose(float(row_fn(u)) * k, float(exact_fn(u)), rtol=1e-9, atol=1e-9)
    return coef, const


def _row_value(rows, u):
    u = u.reshape(2, 2)
    return jnp.sum(rows.coef_i[0] * u[0]) + jnp.sum(rows.coef_j[0] * u[1]) + rows.h[0]


SPEEDS = [(4.0, 3.0), (0.2, 3.0), (3.0, 0.3)]


@pytest.mark.parametrize("speeds", SPEEDS)
def test_crossing_row_is_hdot_plus_alpha_h(speeds):
    _check_yield_rows(speeds)


def test_crossing_rows_exercise_both_barriers():
    kinds = set()
    for speeds in SPEEDS:
        kinds |= _check_yield_rows(speeds)
    assert kinds == {"stop", "time"}, kinds


def _check_yield_rows(speeds):
    """The yielder's row on two straight paths crossing at 60 degrees: it equals ``dh/dt + alpha h`` along the
    double integrator for ``h = max(arrival-time barrier (form A), stopping barrier)``, with ``dh/dt`` from
    ``jax.jvp`` of the barriers written here independently (also below the speed floor, where the passer's term
    vanishes). Both branches of the max are exercised."""
    rng = np.random.default_rng(0)
    params = CBFParams(kind="conflict_point", margin=0.2, conflict_alpha=0.7, conflict_headway=1.3)
    theta = np.pi / 3
    t0, t1 = np.array([1.0, 0.0]), np.array([np.cos(theta), np.sin(theta)])
    a0, a1 = np.array([-40.0, 0.0]), -40.0 * t1
    paths = np.stack([_straight(a0, t0, 80), _straight(a1, t1, 80)])
    zone = 2.2 / np.sin(theta)  # (r_i + r_j + margin) / sin(theta)
    checked, kinds = set(), set()
    for _ in range(6):
        s_true = rng.uniform(6, 25, 2)
        lateral = rng.normal(0, 0.3, 2)
        normals = [np.array([-t[1], t[0]]) for t in (t0, t1)]
        pos = [-s_true[k] * t + lateral[k] * normals[k] for k, t in enumerate((t0, t1))]
        vel = [speeds[k] * t + rng.normal(0, 0.2, 2) * 0.1 for k, t in enumerate((t0, t1))]
        x = jnp.asarray(np.concatenate([np.stack(pos), np.stack(vel)], -1))
        for gamma in ([100.0, 0.01], [0.01, 100.0]):
            rows = _rows(x, paths, gamma, 2.0 * np.stack([t0, t1]), params)
            if int(rows.relation[0]) != RELATION_CROSSING or not bool(rows.uses_conflict_row[0]):
                continue
            p_first = 0 if bool(rows.i_passes[0]) else 1
            y = 1 - p_first
            tangents = (jnp.asarray(t0), jnp.asarray(t1))
            starts = (jnp.asarray(a0), jnp.asarray(a1))

            def barrier(state):
                s0 = [jnp.dot(state[k, :2] - starts[k], tangents[k]) for k in range(2)]
                s = [40.0 - s0[k] for k in range(2)]  # crossing at arc 40 on both paths
                v = [jnp.dot(state[k, 2:], tangents[k]) for k in range(2)]
                tau = jnp.maximum(s[p_first] + zone, 0.0) / jnp.maximum(v[p_first], params.conflict_speed_floor)
                arrive_after = (s[y] - zone) - v[y] * (tau + params.conflict_headway)
                can_stop = (s[y] - zone - params.conflict_stop_gap) - jnp.maximum(v[y], 0.0) ** 2 / (
                    2.0 * params.conflict_stop_brake)
                kinds.add("stop" if can_stop > arrive_after else "time")
                return jnp.maximum(arrive_after, can_stop)  # the union of the two safe sets (yield_row)

            def exact(u, x=x):
                tangent = jnp.concatenate([x[:, 2:], u.reshape(2, 2)], -1)
                h, hdot = jax.jvp(barrier, (x,), (tangent,))
                return hdot + params.conflict_alpha * h

            _check_row(lambda u, rows=rows: _row_value(rows, u), exact, rng)
            checked.add(p_first)
    # Both orders where both agents move; below the floor at least the order the feasibility/key rule picks.
    assert checked == {0, 1} if min(speeds) > 1.0 else checked, checked
    return kinds


def test_following_row_is_bdd_plus_gains():
    """Form B: a leader on the follower's path (one straight, one with a bend, so the virtual vehicle's tangent
    differs from the follower's): the row equals ``bdd + a1 bd + a2 b`` with ``bd, bdd`` from nested JVPs of the
    virtual gap written here."""
    rng = np.random.default_rng(1)
    params = CBFParams(kind="conflict_point", margin=0.2, follow_a1=1.5, follow_a2=0.3, follow_gap=1.0)
    bend = np.array([[-30.0, 0.0], [0.0, 0.0], [0.0, 30.0], [0.0, 30.0]])  # follower's path: +x then +y
    paths = np.stack([bend, bend])
    d = 2.2 + params.follow_gap
    for _ in range(4):
        y_s = rng.uniform(-25, -15)
        leader_on_second = rng.uniform(2, 8)
        x = jnp.asarray([[y_s, rng.normal(0, 0.2), 3.0, 0.1],
                         [rng.normal(0, 0.2), leader_on_second, rng.normal(0, 0.2), 2.0]])
        rows = _rows(x, paths, [1.0, 1.0], np.zeros((2, 2)), params)
        assert int(rows.relation[0]) == RELATION_FOLLOWING and bool(rows.i_passes[0]) is False
        assert bool(rows.uses_conflict_row[0])

        def gap(state):
            s_y = state[0, 0] + 30.0  # first segment, tangent +x
            lam = 30.0 + state[1, 1]  # leader projected on the second segment, tangent +y
            return lam - s_y - d

        def bd_fn(state, u):
            return jax.jvp(gap, (state,), (jnp.concatenate([state[:, 2:], u], -1),))[1]

        def exact(u, x=x):
            u = u.reshape(2, 2)
            b, bd = jax.jvp(gap, (x,), (jnp.concatenate([x[:, 2:], u], -1),))
            _, bdd = jax.jvp(lambda s: bd_fn(s, u), (x,), (jnp.concatenate([x[:, 2:], u], -1),))
            return bdd + params.follow_a1 * bd + params.follow_a2 * b

        _check_row(lambda u, rows=rows: _row_value(rows, u), exact, rng)


def test_swapping_gammas_swaps_the_passer_and_rows_are_normalised():
    states, paths, u_des = _crossing_scene()
    a = _rows(states, paths, [10.0, 0.5], u_des)
    b = _rows(states, paths, [0.5, 10.0], u_des)
    assert int(a.relation[0]) == RELATION_CROSSING and bool(a.uses_conflict_row[0])
    assert bool(a.i_passes[0]) and not bool(b.i_passes[0])  # the less responsible (higher gamma) agent passes
    for rows in (a, b):
        np.testing.assert_allclose(jnp.sum(rows.coef_i**2) + jnp.sum(rows.coef_j**2), 2.0, rtol=1e-12)


def test_order_rule_feasibility_key_and_arrival():
    key_i, key_j = jnp.array([1.0, 3.0, 2.0, 2.0]), jnp.array([2.0, 1.0, 2.0, 5.0])
    eta_i, eta_j = jnp.array([5.0, 5.0, 1.0, 1.0]), jnp.array([1.0, 1.0, 5.0, 5.0])
    yes = jnp.ones(4, bool)
    # the smaller key passes (exact tie: agent i), whatever the arrival
    np.testing.assert_array_equal(choose_passer(key_i, key_j, eta_i, eta_j, yes, yes), [True, False, True, True])
    # An agent that cannot yield passes, whatever the keys; neither can: the earlier arrival.
    np.testing.assert_array_equal(choose_passer(key_i, key_j, eta_i, eta_j, ~yes, yes), [True] * 4)
    np.testing.assert_array_equal(choose_passer(key_i, key_j, eta_i, eta_j, yes, ~yes), [False] * 4)
    np.testing.assert_array_equal(choose_passer(key_i, key_j, eta_i, eta_j, ~yes, ~yes), [False, False, True, True])


@pytest.mark.parametrize("speed", [3.0, 8.0])
def test_weight_ratio_overturns_arrival_advantage_of_t_log10_ratio(speed):
    """The closed-form trade-off of docs/filter.md: agent 0 arrives ``x`` s earlier; agent 1 with ``ratio`` times
    agent 0's weight passes exactly when ``order_time_per_decade log10(ratio) > x``, at any speed (both can still
    stop before the zone)."""
    t = PARAMS.order_time_per_decade
    for ratio in (3.0, 10.0, 100.0):
        edge = t * np.log10(ratio)
        for x in (0.0, 0.9 * edge, 1.1 * edge, edge + 0.5):
            s0 = 15.0  # the later agent stays on its 40 m of path before the crossing
            states, paths, u_des = _crossing_scene(s=(s0, s0 + speed * x), v=(speed, speed))
            w0 = 1.0
            rows = _rows(states, paths, [w0 - BETA1, ratio * w0 - BETA1], u_des)
            assert int(rows.relation[0]) == RELATION_CROSSING
            assert bool(rows.i_passes[0]) == (x > edge), (speed, ratio, x, edge)


def _deadlock_cycles(i_passes, s_i, s_j, ii, jj, n):
    """Cycles ``a0 -> a1 -> ... -> a0`` of waits (each yields to the next) in which every agent meets the crossing
    where it yields before the one where it passes the previous agent: nobody can move (a deadlock)."""
    waits = {}  # (yielder, passer) -> (yielder's arc to that crossing, passer's arc to it)
    for p in range(len(ii)):
        a, b = int(ii[p]), int(jj[p])
        if s_i[p] >= 1e5:  # no crossing
            continue
        if i_passes[p]:
            waits[(b, a)] = (s_j[p], s_i[p])
        else:
            waits[(a, b)] = (s_i[p], s_j[p])
    import itertools
    found = []
    for length in (3, 4):
        for cycle in itertools.permutations(range(n), length):
            if cycle[0] != min(cycle):
                continue
            edges = [(cycle[k], cycle[(k + 1) % length]) for k in range(length)]
            if not all(e in waits for e in edges):
                continue
            # agent cycle[k+1] yields at edge k+1 and passes at edge k
            if all(waits[edges[(k + 1) % length]][0] < waits[edges[k]][1] for k in range(length)):
                found.append(cycle)
    return found


def test_order_keys_form_no_deadlock_cycle_among_many_agents():
    """Random scenes of 5 agents on straight paths through a common area, random speeds and weights 1e-2..1e4:
    the pairwise orders never form a cycle of waits in which each agent yields before the crossing where it has
    priority (module docstring: the weight terms cancel around a cycle)."""
    rng = np.random.default_rng(0)
    n, scenes, cycles, random_order_cycles = 5, 200, 0, 0
    ii, jj = (np.asarray(a) for a in pair_indices(n))
    for _ in range(scenes):
        heading = rng.uniform(0, 2 * np.pi, n)
        direction = np.stack([np.cos(heading), np.sin(heading)], -1)
        through = rng.uniform(-8, 8, (n, 2))
        start = through - direction * rng.uniform(15, 40, (n, 1))
        speed = rng.uniform(0.0, 8.0, n)
        states = np.concatenate([start, direction * speed[:, None]], -1)
        paths = np.stack([_straight(start[k], direction[k], 80) for k in range(n)])
        gamma = 10 ** rng.uniform(-2, 4, n)
        rows = _rows(states, paths, gamma, np.zeros((n, 2)), params=CBFParams(kind="conflict_point", margin=0.2,
                                                                              conflict_brake=1e3))
        s_i, s_j = np.asarray(rows.s_i), np.asarray(rows.s_j)
        cycles += len(_deadlock_cycles(np.asarray(rows.i_passes), s_i, s_j, ii, jj, n))
        random_order_cycles += len(_deadlock_cycles(rng.random(len(ii)) < 0.5, s_i, s_j, ii, jj, n))
    assert cycles == 0
    assert random_order_cycles > 0  # the check finds deadlocks where orders are arbitrary


def test_committed_agent_passes_and_cleared_crossing_has_no_row():
    # Agent 0 at 8 m/s, 6 m from the crossing (zone 2.2 m): it cannot stop before the zone at 4 m/s^2, so it
    # passes even with the lowest gamma.
    states, paths, u_des = _crossing_scene(s=(6.0, 15.0), v=(8.0, 4.0))
    rows = _rows(states, paths, [0.01, 100.0], u_des)
    assert bool(rows.i_passes[0])
    # Agent 0 has left the zone (5 m past the crossing): no crossing row; the braking backstop only.
    states, paths, u_des = _crossing_scene(s=(-5.0, 15.0))
    rows = _rows(states, paths, [1.0, 1.0], u_des)
    assert int(rows.relation[0]) == RELATION_NONE and not bool(rows.uses_conflict_row[0])


def test_without_paths_the_kind_is_the_braking_backstop():
    states, paths, u_des = _crossing_scene()
    rows = _rows(states, paths, [1.0, 1.0], u_des, mask=np.zeros((2, 4), bool))
    braking = pair_rows(jnp.asarray(states), jnp.full(2, 1.0), jnp.ones(2, bool), CBFParams(kind="braking", margin=0.2))
    np.testing.assert_allclose(rows.coef_i, braking.normal, rtol=1e-12)
    np.testing.assert_allclose(rows.coef_j, -braking.normal, rtol=1e-12)
    np.testing.assert_allclose(rows.h, braking.h, rtol=1e-12)
    assert not bool(rows.uses_conflict_row[0])


def test_close_pairs_fall_back_to_the_braking_row():
    # 1.5 m apart at the crossing, closing: the braking barrier is the smaller margin (or the conflict row is out
    # of reach), so the pair's row is the braking row.
    states, paths, u_des = _crossing_scene(s=(2.5, 2.5), v=(3.0, 3.0))
    rows = _rows(states, paths, [1.0, 1.0], u_des)
    braking = pair_rows(jnp.asarray(states), jnp.full(2, 1.0), jnp.ones(2, bool), CBFParams(kind="braking", margin=0.2))
    assert not bool(rows.uses_conflict_row[0])
    np.testing.assert_allclose(rows.h, braking.h, rtol=1e-12)


def test_rows_vectorise_over_pairs_and_are_finite_with_gradients():
    """Four agents at a 4-way crossing (six pairs, one traced computation), one stopped at the floor: finite rows
    and finite gradients with respect to the states."""
    rng = np.random.default_rng(3)
    dirs = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], float)
    starts = -30.0 * dirs + np.array([[0, -2], [2, 0], [0, 2], [-2, 0]])
    paths = np.stack([_straight(s, d, 60) for s, d in zip(starts, dirs)])
    pos = starts + dirs * rng.uniform(8, 20, (4, 1))
    vel = dirs * np.array([[4.0], [0.0], [3.0], [5.0]])
    states = jnp.asarray(np.concatenate([pos, vel], -1))
    u_des = dirs
    rows = _rows(states, paths, [1.0, 2.0, 0.5, 3.0], u_des)
    assert rows.h.shape == (6,) and np.all(np.isfinite(rows.h))
    assert np.sum(np.asarray(rows.relation) == RELATION_CROSSING) >= 4
    grad = jax.grad(lambda s: jnp.sum(_rows(s, paths, [1.0, 2.0, 0.5, 3.0], u_des).h))(states)
    assert np.all(np.isfinite(grad))
    ii, jj = pair_indices(4)
    assert len(ii) == 6


def test_a_follower_yields_where_its_leader_yields():
    """Issue 34's queue cycle: leader L and follower F on one lane, X crossing it. By the keys L (low gamma) yields
    to X and F (high gamma) would pass X, but F cannot cross before L: so X waited for F, stuck behind L, while L
    waited for X. The follower inherits its leader's yield (``queue_consistent_order``)."""
    lane = _straight([-60.0, 0.0], [1, 0], 120)
    cross = _straight([0.0, -60.0], [0, 1], 120)
    states = np.array([[-15.0, 0.0, 4.0, 0.0], [-23.0, 0.0, 4.0, 0.0], [0.0, -16.0, 0.0, 4.0]])  # L, F, X
    paths = np.stack([lane, lane, cross])
    rows = _rows(states, paths, [0.1, 1e4, 10.0], np.zeros((3, 2)))
    pairs = {(int(i), int(j)): p for p, (i, j) in enumerate(zip(*pair_indices(3)))}
    assert int(rows.relation[pairs[0, 1]]) == RELATION_FOLLOWING
    assert not bool(rows.i_passes[pairs[0, 2]])  # X passes L (the keys)
    assert not bool(rows.i_passes[pairs[1, 2]])  # and F, whose own key would have passed X
    # Without the leader the keys alone decide: F passes X.
    alone = _rows(states[1:], paths[1:], [1e4, 10.0], np.zeros((2, 2)))
    assert bool(alone.i_passes[0])


def test_a_slow_passer_does_not_hold_a_far_yielder_to_a_crawl():
    """The yielder's row is the union of "arrive after the passer has left" and "can still stop before the zone":
    a passer crawling at 0.3 m/s 3 m out would hold the yielder 30 m out at 4 m/s to about 2.5 m/s by arrival time
    alone; the stopping barrier lets it drive on (its row holds at zero acceleration) until it must brake."""
    states, paths, u_des = _crossing_scene(s=(3.0, 30.0), v=(0.3, 4.0))
    rows = _rows(states, paths, [1e4, 0.1], u_des)
    assert bool(rows.i_passes[0]) and bool(rows.uses_conflict_row[0])
    assert float(rows.h[0]) > 0.0  # the row at u = 0: satisfied, no braking needed yet
    near = _rows(*_crossing_scene(s=(3.0, 8.0), v=(0.3, 4.0))[:2], [1e4, 0.1], u_des)
    assert bool(near.i_passes[0]) and float(near.h[0]) < 0.0  # 8 m out at 4 m/s it must brake


def test_an_agent_far_off_its_path_has_no_crossing_row():
    """Pushed out of its lane, an agent's projection on its path would hold a crossing it is nowhere near (it
    jammed an intersection in the closed loop): beyond ``path_lost_distance`` its pairs get the braking row."""
    states, paths, u_des = _crossing_scene()
    on = _rows(states, paths, [1.0, 1.0], u_des)
    off = states.copy()
    off[0, 1] = PARAMS.path_lost_distance + 1.0
    lost = _rows(off, paths, [1.0, 1.0], u_des)
    assert int(on.relation[0]) == RELATION_CROSSING
    assert int(lost.relation[0]) == RELATION_NONE and not bool(lost.uses_conflict_row[0])


def test_a_saved_config_with_the_retired_cost_tie_still_loads():
    saved = CBFParams(kind="conflict_point").to_dict() | {"order_tie": 0.2}  # written before issue 34
    assert CBFParams.from_dict(saved) == CBFParams(kind="conflict_point")
    with pytest.raises(ValueError, match="unknown"):
        CBFParams.from_dict({"order_ties": 0.2})
