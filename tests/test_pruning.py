"""Pair pruning (``FilterParams.neighbours``, ``resp_env.pruning``): the pruned filter against the unpruned one.

Exactness (float64, 1e-6): on every scene the pruned filter returns the unpruned solution, either directly
(the binding pairs were all kept) or after its repair (a pruned pair's row was violated, ``pruned_violation``
set, the scene re-solved with it). The scenes are crowded on purpose (agents heading for a common centre) so
that some repairs happen; the test asserts that they did, so it cannot pass on scenes where pruning never
mattered. Gradients of the pruned filter equal the unpruned ones (same QP at the solution). One jitted function
per setting keeps the compile count low (the dense kernel, N = 12).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from resp_env import pruning
from resp_env.cbf import CBFParams, pair_indices
from resp_env.filter import FilterParams, batched_filter, responsibility_filter

X64 = True
N_AGENTS = 12
BATCH = 24
FULL = FilterParams()
PRUNED = FilterParams(neighbours=3)

_filter = jax.jit(batched_filter, static_argnums=5)


def crowded_scenes(seed: int, batch: int = BATCH, n: int = N_AGENTS):
    """Agents on a ring of radius 8-30 m heading for the centre at 2-6 m/s with jitter: many close pairs."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, 2 * np.pi, (batch, n))
    radius = rng.uniform(8.0, 30.0, (batch, n))
    pos = np.stack([radius * np.cos(angle), radius * np.sin(angle)], -1)
    speed = rng.uniform(2.0, 6.0, (batch, n, 1))
    vel = -pos / np.linalg.norm(pos, axis=-1, keepdims=True) * speed + rng.normal(0, 0.5, (batch, n, 2))
    states = np.concatenate([pos, vel], -1)
    u_des = rng.normal(0, 2.0, (batch, n, 2))
    gamma = np.exp(rng.normal(0.0, 1.5, (batch, n)))
    present = rng.uniform(size=(batch, n)) > 0.1
    radii = np.full((batch, n), 0.8)
    return tuple(jnp.asarray(a) for a in (u_des, states, gamma, present, radii))


@pytest.fixture(scope="module")
def solved():
    args = crowded_scenes(0)
    return args, _filter(*args, FULL), _filter(*args, PRUNED)


def binding_per_agent(active_pairs: np.ndarray, n: int = N_AGENTS) -> np.ndarray:
    """``(B, N)``: how many binding rows each agent has in ``active_pairs (B, P)``."""
    ii, jj = pair_indices(n)
    count = np.zeros((active_pairs.shape[0], n), int)
    np.add.at(count, (slice(None), ii), active_pairs)
    np.add.at(count, (slice(None), jj), active_pairs)
    return count


@pytest.mark.slow  # the module's N = 12 float64 fixture (issue 33)
def test_pruned_equals_unpruned_float64(solved):
    """Every scene is the unpruned solution (1e-6), except scenes with an agent in more binding pairs than its k
    slots can hold: those are reported unconverged and get the safe fallback, never a silently wrong answer."""
    args, full, pruned = solved
    assert bool(jnp.all(full.diagnostics.converged))
    ok = np.asarray(pruned.diagnostics.converged)
    over_budget = binding_per_agent(np.asarray(full.diagnostics.active_pairs)).max(axis=1) > PRUNED.neighbours
    assert not np.any(~ok & ~over_budget), "an unconverged pruned scene whose binding pairs fit in the slots"
    assert ok.mean() > 0.9
    np.testing.assert_array_equal(np.asarray(pruned.diagnostics.fallback), ~ok)
    np.testing.assert_allclose(np.asarray(pruned.u)[ok], np.asarray(full.u)[ok], atol=1e-6)
    np.testing.assert_allclose(np.asarray(pruned.slack)[ok], np.asarray(full.slack)[ok], atol=1e-6)
    # Reported over all C(N,2) pairs, as unpruned.
    assert pruned.diagnostics.active_pairs.shape == full.diagnostics.active_pairs.shape
    np.testing.assert_array_equal(np.asarray(pruned.diagnostics.active_pairs)[ok],
                                  np.asarray(full.diagnostics.active_pairs)[ok])
    np.testing.assert_allclose(np.asarray(pruned.diagnostics.min_distance), np.asarray(full.diagnostics.min_distance))
    assert not bool(jnp.any(full.diagnostics.pruned_violation))


@pytest.mark.slow
def test_repairs_happened_and_pruning_prunes(solved):
    """Some scenes needed the repair (a pruned pair would have bound), and at most N k rows were solved."""
    args, full, pruned = solved
    violation = np.asarray(pruned.diagnostics.pruned_violation)
    assert 0 < violation.sum() < BATCH, violation.sum()
    # Without the repair those scenes' first solution violates a pruned pair: check it on one of them.
    b = int(np.nonzero(violation)[0][0])
    u_des, states, gamma, present, radii = (a[b] for a in args)
    params = PRUNED
    gap = pruning.approach_gaps(states, radii, present, params.neighbour_horizon, params.cbf.margin)
    pair_i, pair_j, used = pruning.neighbour_slots(gap, params.neighbours)
    assert pair_i.shape == (N_AGENTS * params.neighbours,)
    kept = pruning.kept_pairs(pair_i, pair_j, used, N_AGENTS)
    binding = np.asarray(full.diagnostics.active_pairs[b])
    assert np.any(binding & ~np.asarray(kept)), "the repaired scene had all its binding pairs kept"


@pytest.mark.slow
def test_pruned_gradients_match_unpruned():
    args = crowded_scenes(1, batch=1)
    u_des, states, gamma, present, radii = (a[0] for a in args)

    def loss(params, gamma, u_des):
        out = responsibility_filter(u_des, states, gamma, present, radii, params)
        return jnp.sum(out.u**2) + jnp.sum(out.u * jnp.arange(N_AGENTS)[:, None])

    grad = jax.jit(jax.grad(loss, argnums=(1, 2)), static_argnums=0)
    for want, got in zip(grad(FULL, gamma, u_des), grad(PRUNED, gamma, u_des)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-8)


def test_neighbour_slots_rank_by_approach_and_deduplicate():
    """Agents on a line: 0 and 1 close (gap 1 m), 2 far behind but closing at 12 m/s (it reaches them within the
    3 s horizon: closest-approach gap -2 m), 3 far ahead; with k = 1 everybody keeps 2, and agent 2 keeps 0 (a
    tie with 1, broken by the lower index), which duplicates 0's slot and takes no second one."""
    states = jnp.asarray([[0.0, 0.0, 0.0, 0.0], [3.0, 0.0, 0.0, 0.0], [-30.0, 0.0, 12.0, 0.0], [60.0, 0.0, 0.0, 0.0]])
    radii = jnp.ones(4)
    gap = pruning.approach_gaps(states, radii, jnp.ones(4, bool), 3.0, 0.0)
    pair_i, pair_j, used = pruning.neighbour_slots(gap, 1)
    pairs = {(int(i), int(j)) for i, j, u in zip(pair_i, pair_j, used) if u}
    assert pairs == {(0, 2), (1, 2), (2, 3)}
    assert int(used.sum()) == 3  # no pair twice
    absent = pruning.approach_gaps(states, radii, jnp.asarray([True, True, False, True]), 3.0, 0.0)
    assert not np.isfinite(np.asarray(absent)[:, 2]).any()


def test_full_pair_index_matches_pair_indices():
    ii, jj = pair_indices(9)
    np.testing.assert_array_equal(np.asarray(pruning.full_pair_index(jnp.asarray(ii), jnp.asarray(jj), 9)),
                                  np.arange(len(ii)))


def test_neighbours_validated():
    with pytest.raises(ValueError, match="neighbours"):
        FilterParams(neighbours=0)
    assert not pruning.prunes(6, 3) and pruning.prunes(12, 3) and not pruning.prunes(12, None)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["collision_cone", "conflict_point"])
def test_pruned_kinds_never_silently_wrong(kind):
    """Every CBF kind runs pruned. The cone rows fire for every pair heading for another, so on these scenes
    agents have more binding pairs than k: each scene is either converged (collision cone: the unpruned
    solution, 1e-6) or reported (unconverged, fallback), and only scenes with an agent over its k slots are
    reported. The conflict-point kind (straight paths ahead): converged or reported, finite controls."""
    params = FilterParams(neighbours=4, cbf=CBFParams(kind=kind))
    u_des, states, gamma, present, radii = crowded_scenes(2, batch=8)
    paths = None
    if kind == "conflict_point":  # straight paths ahead along each velocity
        heading = states[..., 2:] / jnp.linalg.norm(states[..., 2:], axis=-1, keepdims=True)
        paths = states[..., None, :2] + heading[..., None, :] * jnp.linspace(0.0, 40.0, 16)[:, None]
    run = jax.jit(batched_filter, static_argnums=5)
    out = run(u_des, states, gamma, present, radii, params, None, None, None, paths, None)
    ok = np.asarray(out.diagnostics.converged)
    np.testing.assert_array_equal(np.asarray(out.diagnostics.fallback), ~ok)
    assert np.isfinite(np.asarray(out.u)).all()
    if kind == "collision_cone":
        full = run(u_des, states, gamma, present, radii, FilterParams(cbf=params.cbf), None, None, None, None, None)
        assert bool(jnp.all(full.diagnostics.converged))
        np.testing.assert_allclose(np.asarray(out.u)[ok], np.asarray(full.u)[ok], atol=1e-6)
        over = binding_per_agent(np.asarray(full.diagnostics.active_pairs)).max(axis=1) > params.neighbours
        assert not np.any(~ok & ~over)


@pytest.mark.slow
def test_intersection_rollout_pruned_equals_unpruned():
    """The 16-slot intersection (8 agents at reset, arrivals) on k = 3 neighbours: the same rollout as the
    unpruned filter (float64, 1e-6), no collision, no fallback; the step's info reports the repairs."""
    import dataclasses

    from resp_env.env import reset, step
    from resp_env.rollout import rollout_jit
    from scenarios import make_scenario

    scenario = make_scenario("intersection", max_agents=16, n_initial=8, arm_length=60.0, arrival_rate=0.5)
    base = scenario.default_params(horizon=40)
    runs = {}
    for k in (None, 3):
        params = dataclasses.replace(base, filter=dataclasses.replace(base.filter, neighbours=k))
        _, traj = rollout_jit(jax.random.PRNGKey(3), params, scenario, None, 4, 40)
        runs[k] = traj
    np.testing.assert_allclose(np.asarray(runs[3].u_safe), np.asarray(runs[None].u_safe), atol=1e-6)
    assert int(np.asarray(runs[3].collided).sum()) == 0
    assert int(np.asarray(runs[3].filter_fallback).sum()) == 0
    params = dataclasses.replace(base, filter=dataclasses.replace(base.filter, neighbours=3))
    state, _ = reset(jax.random.PRNGKey(0), params, scenario)
    _, _, _, _, _, info = jax.jit(step, static_argnums=3)(jax.random.PRNGKey(1), state, state.gamma, params)
    assert info.filter_pruned_violation.shape == () and info.filter_pruned_violation.dtype == jnp.bool_
