"""Two-agent crossing encounters of the intersection (and merges), and who passes first (issue 34's protocol).

Each encounter puts two agents of ``intersection_v0``'s geometry on crossing routes: straight against straight on
perpendicular arms (``PERPENDICULAR``), or a left turn against the oncoming straight (``LEFT_VS_ONCOMING``). Agent
k drives at ``speed_k ~ U(speed)`` (its desired speed too) and reaches the crossing of the two routes at the
constant-speed arrival time ``t_k``: ``t_0, t_1 = T -/+ gap / 2`` with ``T ~ U(mean_arrival_s)`` and
``|gap| ~ U(min_gap_s, max_gap_s)`` with a random sign (``gap = t_1 - t_0 > 0``: agent 0 arrives first). The
arms are ``ARM_LENGTH`` long (longer than ``intersection_v0``'s 30 m, so that gaps of 3 s fit). Gammas: the lower one
log-uniform in ``low_gamma``, the higher one ``ratio`` times it with ``log ratio ~ U(log ratio_range)``, on a
random agent. Every encounter is run twice, as drawn and with the two gammas swapped.

``merge_encounters`` draws the same protocol on ``merge_v0``'s geometry: a main-road agent and a ramp agent
reaching the merge point (where their paths meet and then share the road).

``passing_order`` rolls the encounters out (one batched, vmapped rollout) and reports who passes the crossing
first in each world: an agent has passed once its arc length along its route has gone past the crossing, or once
it has left (reached its exit). Used by tests/test_conflict_point_env.py and ``bench/crossing_order.py``.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from resp_env.conflict_point import path_meeting, project, segments
from resp_env.env_types import GAMMA_RANGE, EnvParams
from resp_env.rollout import episode
from resp_env.types import Scene
from scenarios.intersection import IntersectionConfig, IntersectionScenario, route_table
from scenarios.merge import MergeConfig, MergeScenario
from scenarios.merge import route_table as merge_route_table

PERPENDICULAR, LEFT_VS_ONCOMING, MERGE = 0, 1, 2
STRAIGHT, LEFT = 0, 1  # route indices of ``scenarios.intersection.ROUTES``
STOPPED_SPEED = 0.1  # m/s: slower than this counts as standing still
ARM_LENGTH = 50.0  # m


@dataclasses.dataclass(frozen=True)
class EncounterConfig:
    """The draw of ``crossing_encounters`` (module docstring); ``left_share``: the share of left-vs-oncoming."""

    n: int = 256
    left_share: float = 96 / 256
    speed: tuple[float, float] = (3.0, 5.0)
    mean_arrival_s: tuple[float, float] = (4.5, 5.5)
    min_gap_s: float = 0.0
    max_gap_s: float = 1.0
    low_gamma: tuple[float, float] = (0.3, 3.0)
    ratio_range: tuple[float, float] = (10.0, 100.0)
    seed: int = 0


class Encounters(eqx.Module):
    """``n`` encounters: ``scene`` (batched ``Scene``, 2 agents), ``gamma (n, 2)`` as drawn, ``gap_s (n,)``
    (``t_1 - t_0``), ``to_crossing (n, 2)`` (arc length from each agent's start to the crossing, m), ``kind (n,)``
    (``PERPENDICULAR`` / ``LEFT_VS_ONCOMING``)."""

    scene: Scene
    gamma: Float[Array, "n 2"]
    gap_s: Float[Array, "n"]
    to_crossing: Float[Array, "n 2"]
    kind: Int[Array, "n"]


def _crossing_arcs(route_a: np.ndarray, route_b: np.ndarray, clear: float) -> tuple[float, float]:
    """Arc lengths of the first crossing of two routes from their waypoint 1 (the box edge)."""
    meeting = path_meeting(route_a, route_b, clear)
    assert meeting is not None, "the routes do not cross"
    edge_a = float(np.linalg.norm(route_a[1] - route_a[0]))
    edge_b = float(np.linalg.norm(route_b[1] - route_b[0]))
    return meeting[0] - edge_a, meeting[1] - edge_b


def crossing_encounters(config: EncounterConfig = EncounterConfig(),
                        geometry: IntersectionConfig | None = None) -> Encounters:
    """Draw the encounters (module docstring), seeded by ``config.seed``."""
    geometry = encounter_geometry() if geometry is None else geometry
    rng = np.random.default_rng(config.seed)
    table = route_table(geometry)
    clear = 2 * geometry.radius
    n = config.n
    kind = (rng.random(n) < config.left_share).astype(np.int32)
    arm = rng.integers(0, 4, n)
    # Agent 0 is always the first route of the pair; which one arrives first is the gap's sign.
    pair_routes = {PERPENDICULAR: ((0, STRAIGHT), (1, STRAIGHT)), LEFT_VS_ONCOMING: ((0, LEFT), (2, STRAIGHT))}
    speed = rng.uniform(*config.speed, (n, 2))
    mean = rng.uniform(*config.mean_arrival_s, n)
    gap = rng.uniform(config.min_gap_s, config.max_gap_s, n) * rng.choice([-1.0, 1.0], n)
    arrival = np.stack([mean - gap / 2, mean + gap / 2], -1)
    to_crossing = speed * arrival
    routes = np.zeros((n, 2) + table.shape[2:], np.float32)
    position = np.zeros((n, 2, 2), np.float32)
    for k, ((arm_a, route_a), (arm_b, route_b)) in pair_routes.items():
        into_box = _crossing_arcs(table[arm_a, route_a], table[arm_b, route_b], clear)
        for b in np.flatnonzero(kind == k):
            for agent, (arm_k, route_k) in enumerate(((arm_a, route_a), (arm_b, route_b))):
                route = table[(arm_k + arm[b]) % 4, route_k].copy()
                inward = (route[1] - route[0]) / np.linalg.norm(route[1] - route[0])
                before_box = to_crossing[b, agent] - into_box[agent]
                if not 0.0 <= before_box <= np.linalg.norm(route[1] - route[0]):
                    raise ValueError(f"encounter {b}: agent {agent} would start {before_box:.1f} m before the box, "
                                     "outside its arm; narrow speed or mean_arrival_s")
                route[0] = route[1] - inward * before_box
                routes[b, agent], position[b, agent] = route, route[0]
    inward = (routes[:, :, 1] - routes[:, :, 0])
    inward /= np.maximum(np.linalg.norm(inward, axis=-1, keepdims=True), 1e-9)
    gamma = _pair_gammas(rng, config, n)
    states = np.concatenate([position, inward * speed[..., None]], -1)
    scene = Scene(states=jnp.asarray(states, jnp.float32), present=jnp.ones((n, 2), bool),
                  radii=jnp.full((n, 2), geometry.radius), route=jnp.asarray(routes),
                  desired_speed=jnp.asarray(speed, jnp.float32), u_des=jnp.zeros((n, 2, 2)),
                  agent_id=jnp.tile(jnp.arange(2, dtype=jnp.int32), (n, 1)))
    return Encounters(scene=scene, gamma=jnp.asarray(gamma, jnp.float32), gap_s=jnp.asarray(gap, jnp.float32),
                      to_crossing=jnp.asarray(to_crossing, jnp.float32), kind=jnp.asarray(kind))


def _pair_gammas(rng: np.random.Generator, config: EncounterConfig, n: int) -> np.ndarray:
    """``(n, 2)`` gammas: the lower log-uniform in ``low_gamma``, the higher ``ratio`` times it, on a random agent."""
    low = np.exp(rng.uniform(*np.log(config.low_gamma), n))
    ratio = np.exp(rng.uniform(*np.log(config.ratio_range), n))
    high_on = rng.integers(0, 2, n)
    return np.where(high_on[:, None] == np.arange(2), (low * ratio)[:, None], low[:, None])


def merge_encounters(config: EncounterConfig = EncounterConfig(), geometry: MergeConfig | None = None) -> Encounters:
    """Two-agent merges (``scenarios.merge``'s geometry, ``merge_geometry``): agent 0 on the main road, agent 1 on
    the ramp, reaching the merge point at the constant-speed arrival times of the module docstring (the same draw
    of speeds, arrival gaps and gammas as ``crossing_encounters``; ``kind`` is ``MERGE``)."""
    geometry = merge_geometry() if geometry is None else geometry
    rng = np.random.default_rng(config.seed)
    n = config.n
    speed = rng.uniform(*config.speed, (n, 2))
    mean = rng.uniform(*config.mean_arrival_s, n)
    gap = rng.uniform(config.min_gap_s, config.max_gap_s, n) * rng.choice([-1.0, 1.0], n)
    to_crossing = speed * np.stack([mean - gap / 2, mean + gap / 2], -1)
    if to_crossing.max() > geometry.arm_length:
        raise ValueError(f"an agent would start {to_crossing.max():.1f} m before the merge, beyond its "
                         f"{geometry.arm_length:g} m road; narrow speed or mean_arrival_s")
    routes = np.broadcast_to(merge_route_table(geometry), (n, 2, 3, 2)).copy()
    inward = routes[:, :, 1] - routes[:, :, 0]
    inward /= np.linalg.norm(inward, axis=-1, keepdims=True)
    routes[:, :, 0] = routes[:, :, 1] - inward * to_crossing[..., None]
    gamma = _pair_gammas(rng, config, n)
    states = np.concatenate([routes[:, :, 0], inward * speed[..., None]], -1)
    scene = Scene(states=jnp.asarray(states, jnp.float32), present=jnp.ones((n, 2), bool),
                  radii=jnp.full((n, 2), geometry.radius), route=jnp.asarray(routes, jnp.float32),
                  desired_speed=jnp.asarray(speed, jnp.float32), u_des=jnp.zeros((n, 2, 2)),
                  agent_id=jnp.tile(jnp.arange(2, dtype=jnp.int32), (n, 1)))
    return Encounters(scene=scene, gamma=jnp.asarray(gamma, jnp.float32), gap_s=jnp.asarray(gap, jnp.float32),
                      to_crossing=jnp.asarray(to_crossing, jnp.float32), kind=jnp.full(n, MERGE, jnp.int32))


class Passing(eqx.Module):
    """Per world ``(W,)``: ``first (W,)`` the agent that passed first (-1: neither passed), ``passed (W, 2)``,
    ``pass_step (W, 2)`` (first step past the crossing; ``n_steps`` if never), ``collided (W,)``,
    ``longest_stop_s (W,)`` (longest time an agent present stood still, s)."""

    first: Int[Array, "W"]
    passed: Bool[Array, "W 2"]
    pass_step: Int[Array, "W 2"]
    collided: Bool[Array, "W"]
    longest_stop_s: Float[Array, "W"]


def _longest_run(flags: Bool[Array, "T"]) -> Int[Array, ""]:
    def step(carry, f):
        run, best = carry
        run = jnp.where(f, run + 1, 0)
        return (run, jnp.maximum(best, run)), None

    (_, best), _ = jax.lax.scan(step, (jnp.int32(0), jnp.int32(0)), flags)
    return best


@eqx.filter_jit
def _passing(params: EnvParams, scene: Scene, gamma: Array, to_crossing: Array, n_steps: int) -> Passing:
    def one(scene, gamma, to_crossing):
        _, traj = episode(jax.random.PRNGKey(0), params, scene, lambda k, o, s, p: gamma, n_steps)
        seg = segments(scene.route, jnp.ones(scene.route.shape[:2], bool))
        start, _, _, _ = project(scene.states[:, :2], seg)
        arc = jax.vmap(lambda pos: project(pos, seg)[0])(traj.states[1:, :, :2])  # (T, 2)
        present = traj.present[1:] & (traj.agent_id[1:] == jnp.arange(2))
        past = (arc - start >= to_crossing) | ~present
        pass_step = jnp.where(jnp.any(past, 0), jnp.argmax(past, 0), n_steps)
        passed = pass_step < n_steps
        first = jnp.where(~passed.any(), -1, jnp.where(pass_step[0] <= pass_step[1], 0, 1))
        speed = jnp.linalg.norm(traj.states[1:, :, 2:], axis=-1)
        still = present & (speed < STOPPED_SPEED)
        longest = jnp.maximum(_longest_run(still[:, 0]), _longest_run(still[:, 1]))
        return Passing(first=first, passed=passed, pass_step=pass_step, collided=jnp.any(traj.collided),
                       longest_stop_s=longest * params.dt)

    return jax.vmap(one)(scene, gamma, to_crossing)


def passing_order(params: EnvParams, encounters: Encounters, n_steps: int = 400) -> dict:
    """Run every encounter as drawn and with its gammas swapped (``2 n`` worlds) under ``params`` (two slots, no
    arrivals) and summarise who passes first (module docstring). Returns the shares of worlds where the higher
    gamma passes first and where the earlier arrival does, the share of encounters whose order the swap flips (in
    all and per arrival-gap bin ``GAP_BINS``), worlds where an agent never passed, collisions and the longest
    stop (s)."""
    scene = encounters.scene
    both = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, x]), scene)
    gamma = jnp.concatenate([encounters.gamma, encounters.gamma[:, ::-1]])
    to_crossing = jnp.concatenate([encounters.to_crossing, encounters.to_crossing])
    result = jax.device_get(_passing(params, both, gamma, to_crossing, n_steps))
    n = encounters.gamma.shape[0]
    first = np.asarray(result.first)
    gamma = np.asarray(gamma)
    higher = np.argmax(gamma, -1)
    equal = gamma[:, 0] == gamma[:, 1]
    gap = np.concatenate([np.asarray(encounters.gap_s)] * 2)
    earlier = np.where(gap > 0, 0, 1)
    flips = first[:n] != first[n:]
    abs_gap = np.abs(np.asarray(encounters.gap_s))
    by_bin = {}
    for lo, hi in GAP_BINS:
        sel = (abs_gap >= lo) & (abs_gap < hi)
        if sel.any():
            sel2 = np.concatenate([sel, sel])
            by_bin[f"{lo:g}-{hi:g}"] = {"n": int(sel.sum()), "swap_flips": float(flips[sel].mean()),
                                        "earlier_arrival_first": float(np.mean(first[sel2] == earlier[sel2]))}
    return {
        "worlds": int(2 * n),
        "higher_gamma_first": float(np.mean(first[~equal] == higher[~equal])) if (~equal).any() else None,
        "earlier_arrival_first": float(np.mean(first == earlier)),
        "swap_flips": float(flips.mean()),
        "swap_flips_by_gap_s": by_bin,
        "never_passed": int((~np.asarray(result.passed)).any(-1).sum()),
        "collisions": int(np.asarray(result.collided).sum()),
        "longest_stop_s": float(np.asarray(result.longest_stop_s).max()),
    }


GAP_BINS = ((0.0, 0.1), (0.1, 0.25), (0.25, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 3.0), (3.0, np.inf))


def encounter_geometry() -> IntersectionConfig:
    """``intersection_v0``'s geometry with ``ARM_LENGTH`` arms, two slots, no arrivals."""
    return IntersectionConfig(max_agents=2, n_initial=2, arrival_process="none", arm_length=ARM_LENGTH)


def merge_geometry() -> MergeConfig:
    """``merge_v0``'s geometry with ``ARM_LENGTH`` roads, two slots, no arrivals."""
    return MergeConfig(max_agents=2, n_initial=2, arrival_process="none", arm_length=ARM_LENGTH)


def encounter_params(kind: str, n_steps: int = 400, cbf_overrides: dict | None = None, merge: bool = False,
                     **filter_overrides) -> EnvParams:
    """The intersection scenario's default params (``encounter_geometry``; ``merge``: the merge's,
    ``merge_geometry``) on CBF ``kind``; ``cbf_overrides`` and ``filter_overrides`` replace fields of its
    ``CBFParams`` and ``FilterParams``."""
    scenario = MergeScenario(config=merge_geometry()) if merge else IntersectionScenario(config=encounter_geometry())
    default = scenario.default_params().filter
    cbf = dataclasses.replace(default.cbf, kind=kind, **(cbf_overrides or {}))
    filter_params = dataclasses.replace(default, cbf=cbf, **filter_overrides)
    floor, ceiling = filter_params.gamma_range  # gammas the env accepts: within the filter's range
    return scenario.default_params(filter=filter_params, horizon=n_steps,
                                   gamma_action_range=(max(GAMMA_RANGE[0], floor), min(GAMMA_RANGE[1], ceiling)))
