"""A synthetic intersection dataset with known gamma: ground truth for "who yields" (``resp data synthetic``).

The simulated 4-way crossing (``scenarios.intersection``, ``intersection_v0``'s scenario) is run closed loop on a
CBF kind (default ``conflict_point``, the paper's objective) with every agent's gamma drawn at its arrival from the
``priority_road`` law (``resp_env.gamma_laws``: an assertive class, gamma 10-30, likelier on the law's priority
side, by default a straight route; a yielding class, gamma 0.3-1). Agents enter at half their desired speed by
default (``entry_speed_fraction``). The rollouts are written in the INTERACTION layout, so the real-data pipeline reads
them unchanged (``resp data interaction``), with the crossing's Lanelet2 map:

- ``ROOT/recorded_trackfiles/<scenario>/vehicle_tracks_NNN.csv``: one file per simulated episode
  (``training.data.export.export_trajectory``: ``track_id = agent id + 1``);
- ``ROOT/maps/<scenario>.osm``: the crossing's lanelets (``training.data.crossing_map``), the map ``resp data
  interaction`` picks up by default, so scenes carry the lane paths the conflict-point rows need;
- ``ROOT/true_gamma/<scenario>/vehicle_tracks_NNN.csv``: the ground truth, ``track_id, gamma, assertive,
  major_road, priority`` per track of the same-named track file (``true_gamma_of``; ``priority``: on the law's
  priority side, the major road or a straight route by the law's ``basis``);
- ``ROOT/synthetic.json``: the configuration, the seed and what the simulation did (collisions, fallbacks,
  agents through).

Why the settings match the pipeline's: gamma is identifiable from the tracks only through the filter and desired
policy that made them, so the recordings are written for the pipeline to rebuild both exactly:

- desired policy: the cache's ``linear_feedback`` along the recorded heading at ``--desired-speed``, gain 0.5, is
  the simulation's (every agent at one desired speed, 4 m/s) once ``psi_rad`` is the heading the env steered to
  (its route's next waypoint, ``desired_heading``), not the velocity's (they differ on the turns);
- footprint: ``length = width = 2 r``, so the caches' default ``half_width`` disc is the simulated disc;
- filter: the CBF kind and radius margin of the simulation, stated in ``synthetic.json`` as the ``resp train
  transformer`` flags (``train_flags``: ``--cbf-kind conflict_point --cbf-margin 0.2 --objective paper``).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from resp_env.desired import DesiredPolicy
from resp_env.atomic import atomic_open
from resp_env.gamma_laws import PriorityRoadLaw, on_major_road, on_priority_side
from resp_env.gamma_sampler import GammaSampler
from training.data.export import export_trajectory, trajectory_tracks
from scenarios.closed_loop import with_cbf_kind
from scenarios.registry import make_scenario
from resp_env.features import heading_from_velocity
from resp_env.rollout import rollout_episodes_jit
from training.data.crossing_map import write_crossing_map

SCENARIO = "sim_intersection"
TRUE_GAMMA_DIR = "true_gamma"
TRUE_GAMMA_COLUMNS = ("track_id", "gamma", "assertive", "major_road", "priority")


@dataclasses.dataclass(frozen=True)
class SyntheticIntersectionConfig:
    """What ``write_synthetic_intersection`` simulates: ``n_episodes`` episodes of ``n_steps`` (0.1 s) each."""

    n_episodes: int = 48
    n_steps: int = 1200
    seed: int = 0
    cbf_kind: str = "conflict_point"
    max_agents: int = 8
    arrival_rate: float = 0.2
    desired_speed: float = 4.0
    desired_gain: float = 0.5
    # Below 1 every agent accelerates after it enters: its gamma shows in the paper objective's gain there, where
    # a cruising agent's shows only in binding rows (docs/results.md, "Ground truth in simulation").
    entry_speed_fraction: float = 0.5
    chunk: int = 16
    scenario: str = SCENARIO
    # The route basis: the priority side (straight routes) is visible to an ego-frame model; the road basis is not.
    law: PriorityRoadLaw = PriorityRoadLaw(basis="route")

    def __post_init__(self) -> None:
        if self.n_episodes < 1 or self.n_steps < 2 or self.chunk < 1:
            raise ValueError(f"n_episodes >= 1, n_steps >= 2 and chunk >= 1 required, got {self}")
        if not self.scenario or os.sep in self.scenario:
            raise ValueError(f"scenario must be a plain directory name, got {self.scenario!r}")

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        out["law"] = {"kind": "priority_road", **{f.name: getattr(self.law, f.name) for f in dataclasses.fields(self.law)}}
        return out


def simulation_params(config: SyntheticIntersectionConfig):
    """``(scenario, EnvParams)`` of the simulation: the intersection on ``config.cbf_kind`` with the law's gammas."""
    speed = (config.desired_speed, config.desired_speed)
    scenario = make_scenario("intersection", max_agents=config.max_agents, arrival_rate=config.arrival_rate,
                             speed=speed, entry_speed_fraction=config.entry_speed_fraction)
    # desired_heading inverts the linear_feedback policy, so the simulation runs on it
    params = with_cbf_kind(scenario, config.cbf_kind, horizon=config.n_steps,
                           desired=DesiredPolicy("linear_feedback", config.desired_gain),
                           gamma=GammaSampler(kind="priority_road", priority_law=config.law))
    return scenario, params


def desired_heading(trajectory, desired_gain: float) -> np.ndarray:
    """``(T+1, B, N)`` the heading (rad) each slot's linear-feedback u_des steered to: ``u_des = k (v_d [cos psi,
    sin psi] - v)`` inverted, ``psi = atan2(u_des / k + v)``; the last state (no u_des) keeps the previous
    step's heading, an agent first seen there its velocity's."""
    vel = np.asarray(trajectory.states[:-1, ..., 2:], np.float64)
    aim = np.asarray(trajectory.u_des, np.float64) / desired_gain + vel  # = v_d [cos psi, sin psi]
    psi = np.arctan2(aim[..., 1], aim[..., 0])
    last = np.asarray(heading_from_velocity(np.asarray(trajectory.states[-1:, ..., 2:]), np.asarray(trajectory.present[-1:])))
    same = np.asarray(trajectory.agent_id[-1]) == np.asarray(trajectory.agent_id[-2])
    last = np.where(same, psi[-1], last[0])
    return np.concatenate([psi, last[None]], axis=0)


def _true_gamma_rows(trajectory, env_index: int, dt: float, law: PriorityRoadLaw) -> list[str]:
    """``track_id, gamma, assertive, major_road, priority`` of every agent of one episode (its gamma, velocity and
    route at its first step; the law's two gamma ranges are disjoint, so the class follows from gamma)."""
    tracks = trajectory_tracks(trajectory, env_index, dt)
    ids = np.asarray(trajectory.agent_id[:-1, env_index])
    present = np.asarray(trajectory.present[:-1, env_index])
    gamma = np.asarray(trajectory.gamma[:, env_index])
    states = np.asarray(trajectory.states[:-1, env_index])
    routes = np.asarray(trajectory.route[:-1, env_index])
    # Each track's first (frame, slot), then the law's features of all of them at once (one call, not one per agent).
    first = np.array([np.argwhere(present & (ids == track_id - 1))[0] for track_id in tracks["track_ids"]]).reshape(-1, 2)
    frame, slot = first[:, 0], first[:, 1]
    g = gamma[frame, slot]
    assertive = g >= law.assertive[0] * (1.0 - 1e-6)
    major = np.asarray(on_major_road(states[frame, slot]))
    priority = np.asarray(on_priority_side(states[frame, slot], routes[frame, slot], law))
    return [f"{track_id},{float(gk):.6g},{int(a)},{int(m)},{int(pr)}"
            for track_id, gk, a, m, pr in zip(tracks["track_ids"], g, assertive, major, priority)]


def train_flags(params) -> str:
    """The ``resp train transformer`` flags whose filter is the simulation's (kind, radius margin and objective:
    the trainer's default objective on a kind need not be the one the data were simulated with)."""
    return (f"--cbf-kind {params.filter.cbf.kind} --cbf-margin {params.filter.cbf.margin:g} "
            f"--objective {params.filter.objective}")


def write_synthetic_intersection(root: str | os.PathLike, config: SyntheticIntersectionConfig = SyntheticIntersectionConfig(),
                                 progress=None) -> dict:
    """Simulate and write the dataset under ``root`` (module docstring); returns the summary also written to
    ``root/synthetic.json``. ``progress(done, total)`` is called after each chunk of episodes."""
    import jax

    root = Path(root)
    scenario, params = simulation_params(config)
    keys = jax.random.split(jax.random.PRNGKey(config.seed), config.n_episodes)
    summary = {"episodes": 0, "tracks": 0, "colliding_episodes": 0, "fallback_steps": 0, "assertive_tracks": 0,
               "major_road_tracks": 0, "priority_tracks": 0, "arrived": 0}
    truth_dir = root / TRUE_GAMMA_DIR / config.scenario
    for start in range(0, config.n_episodes, config.chunk):
        chunk_keys = keys[start:start + config.chunk]
        pad = config.chunk - chunk_keys.shape[0]
        if pad:  # one compiled program for every chunk: pad the last one with repeats and drop them
            chunk_keys = jax.numpy.concatenate([chunk_keys, jax.numpy.repeat(chunk_keys[-1:], pad, axis=0)])
        _, trajectory = rollout_episodes_jit(chunk_keys, params, scenario, None, config.n_steps)
        n_real = config.chunk - pad
        trajectory = jax.tree_util.tree_map(lambda a: a[:, :n_real], trajectory)
        heading = desired_heading(trajectory, params.desired.gain)
        export_trajectory(trajectory, root, config.scenario, params.dt, first_file=start, heading=heading)
        truth_dir.mkdir(parents=True, exist_ok=True)
        for b in range(n_real):
            rows = _true_gamma_rows(trajectory, b, params.dt, config.law)
            with atomic_open(truth_dir / f"vehicle_tracks_{start + b:03d}.csv", "w", newline="") as handle:
                handle.write("\n".join([",".join(TRUE_GAMMA_COLUMNS)] + rows) + "\n")
            summary["tracks"] += len(rows)
            summary["assertive_tracks"] += sum(int(r.split(",")[2]) for r in rows)
            summary["major_road_tracks"] += sum(int(r.split(",")[3]) for r in rows)
            summary["priority_tracks"] += sum(int(r.split(",")[4]) for r in rows)
        summary["episodes"] += n_real
        summary["colliding_episodes"] += int(np.asarray(trajectory.collided).any(axis=(0, 2)).sum())
        summary["fallback_steps"] += int(np.asarray(trajectory.filter_fallback).sum())
        summary["arrived"] += int(np.asarray(trajectory.arrived).sum())
        if progress is not None:
            progress(summary["episodes"], config.n_episodes)
    write_crossing_map(root / "maps" / f"{config.scenario}.osm", box_half=scenario.config.box_half,
                       lane_offset=scenario.config.lane_offset, arm_length=scenario.config.arm_length)
    record = {"config": config.to_json(), "summary": summary, "dt": params.dt,
              "filter": {"cbf_kind": params.filter.cbf.kind, "cbf_margin": params.filter.cbf.margin,
                         "objective": params.filter.objective, "beta1": params.filter.beta1},
              "train_flags": train_flags(params)}
    with atomic_open(root / "synthetic.json", "w") as handle:
        json.dump(record, handle, indent=2)
    return record


def true_gamma_of(track_file: str | os.PathLike) -> dict[str, float] | None:
    """``{track_id: gamma}`` of the ground-truth file beside a synthetic track file (module docstring), or None
    where the recording has none (real data)."""
    track_file = Path(track_file)
    truth = track_file.parent.parent.parent / TRUE_GAMMA_DIR / track_file.parent.name / track_file.name
    if not truth.is_file():
        return None
    lines = truth.read_text().splitlines()
    header = lines[0].split(",")
    if tuple(header[:2]) != TRUE_GAMMA_COLUMNS[:2]:
        raise ValueError(f"{truth}: line 1 must start with {','.join(TRUE_GAMMA_COLUMNS[:2])}, got {lines[0]!r}")
    out = {}
    for number, line in enumerate(lines[1:], start=2):
        fields = line.split(",")
        try:
            out[fields[0]] = float(fields[1])
        except (IndexError, ValueError):
            raise ValueError(f"{truth}: line {number}: expected track_id,gamma,..., got {line!r}") from None
    return out


def true_gamma_table(table) -> np.ndarray | None:
    """``(K,)`` true gamma of every track of a ``TrackTable`` read from a synthetic dataset (NaN for a track its
    file's ground truth lacks), or None where no file of the table has ground truth."""
    per_file = [true_gamma_of(path) for path in table.files]
    if all(truth is None for truth in per_file):
        return None
    out = np.full(table.n_tracks, np.nan)
    for k in range(table.n_tracks):
        truth = per_file[int(table.source[k])]
        if truth is not None:
            out[k] = truth.get(str(table.track_id[k]), np.nan)
    return out
