"""Does gamma mean responsibility? The yield test of ``resp eval transformer --yield`` (``yield.json``).

Conflicts (over the whole test-split tracks of a cache, every recording file pooled): for two tracks of the same
recording, the closest approach of their *paths*, ``min_{ta, tb} |p_A(ta) - p_B(tb)|``, at the points
``(ta*, tb*)``. The pair crosses when that distance is below ``conflict_distance`` (2 m), the two points are
reached at least ``min_time_gap`` (1 s) apart (not side by side) and the headings there differ by at least
``min_heading_deg`` (30 degrees: not following in one lane). The agent that reaches the conflict point later
yielded; ``t_pass = min(ta*, tb*)`` is when the first one passes.

At each lead time L (2 s and 4 s) the pair is scored in a test scene at frame ``t_pass - L`` that holds both
agents (ego = the yielder if the passer is among its nearest slots, else the other way round):

- ``auc_prior``: AUC with which the model's gamma at the prior mean ranks the yielder as the more responsible
  (lower gamma): ``P(gamma_yielder < gamma_passer)``, ties 1/2; ``auc_posterior``: the same at the posterior
  mean (which sees the recorded control at that time);
- ``auc_cv_arrival``: the kinematic heuristic "the later constant-velocity arrival yields" on the same pairs
  (arrival time = distance to the conflict point / current speed; never for an agent slower than 0.1 m/s);
- ``ci_low, ci_high``: bootstrap 95% interval of ``auc_prior`` (resampled pairs);
- genuine conflicts: pairs whose constant-velocity arrival times are within ``genuine_window`` (1 s):
  ``n_genuine``, ``auc_prior_genuine``, ``auc_cv_arrival_genuine``.

``gamma_spread`` reports the standard deviation of gamma across scenes (of the scene-mean), across agents within
a scene (of the z-mean) and across z samples (per agent), on random test scenes.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from training.data.interaction import recording_of_file

FRAMES_PER_S = 10


@dataclasses.dataclass(frozen=True)
class YieldConfig:
    leads_s: tuple[float, ...] = (2.0, 4.0)
    conflict_distance: float = 2.0
    min_time_gap: float = 1.0
    min_heading_deg: float = 30.0
    genuine_window: float = 1.0
    bootstrap: int = 1000
    seed: int = 0
    stride: int = 2  # path points every `stride` frames for the closest-approach search


@dataclasses.dataclass(frozen=True)
class Conflict:
    yielder: int  # track index
    passer: int
    t_pass: int  # frame the passer reaches the conflict point
    point: np.ndarray  # (2,) conflict point (midpoint of the two path points)


def _split_rows(scene_set, split: str | None) -> np.ndarray:
    """Rows of the table that are egos of ``split``'s scenes (that split's part of every track)."""
    return np.unique(scene_set.scene_rows[scene_set.indices(split), 0])


def find_conflicts(scene_set, config: YieldConfig = YieldConfig(), split: str | None = "test") -> list[Conflict]:
    """Crossing pairs of the tracks' ``split`` part (module docstring; ``None``: whole tracks)."""
    table = scene_set.table
    rows = _split_rows(scene_set, split)
    recording = recording_of_file(table.files)[table.row_source]
    by_track: dict[int, np.ndarray] = {}
    for track in np.unique(table.track[rows]):
        r = rows[table.track[rows] == track]
        by_track[int(track)] = r[:: config.stride]
    tracks = sorted(by_track)
    out = []
    cos_min = np.cos(np.radians(config.min_heading_deg))
    for a_i, a in enumerate(tracks):
        ra = by_track[a]
        pa = np.stack([table.x[ra], table.y[ra]], -1)
        for b in tracks[a_i + 1:]:
            rb = by_track[b]
            if recording[ra[0]] != recording[rb[0]]:
                continue
            # Only pairs present within 10 s of each other can be in one scene at a lead time.
            if table.frame[rb].min() > table.frame[ra].max() + 100 or table.frame[ra].min() > table.frame[rb].max() + 100:
                continue
            pb = np.stack([table.x[rb], table.y[rb]], -1)
            d = np.linalg.norm(pa[:, None] - pb[None], axis=-1)
            ia, ib = np.unravel_index(np.argmin(d), d.shape)
            if d[ia, ib] >= config.conflict_distance:
                continue
            fa, fb = int(table.frame[ra[ia]]), int(table.frame[rb[ib]])
            if abs(fa - fb) < config.min_time_gap * FRAMES_PER_S:
                continue
            va = np.array([table.vx[ra[ia]], table.vy[ra[ia]]])
            vb = np.array([table.vx[rb[ib]], table.vy[rb[ib]]])
            na, nb = np.linalg.norm(va), np.linalg.norm(vb)
            if na < 0.1 or nb < 0.1 or va @ vb / (na * nb) > cos_min:
                continue
            point = 0.5 * (pa[ia] + pb[ib])
            yielder, passer = (a, b) if fa > fb else (b, a)
            out.append(Conflict(yielder=yielder, passer=passer, t_pass=min(fa, fb), point=point))
    return out


def cv_arrival(state: np.ndarray, point: np.ndarray) -> float:
    """Constant-speed arrival time (s) at ``point`` of ``state [x, y, vx, vy]``: distance / speed (the path to a
    conflict point bends for turning agents, so the distance is not projected on the velocity); inf below
    0.1 m/s."""
    speed = float(np.hypot(state[2], state[3]))
    if speed < 0.1:
        return float("inf")
    return float(np.hypot(*(point - state[:2]))) / speed


def _pair_scenes(scene_set, conflicts: list[Conflict], lead_frames: int):
    """For each conflict: (scene index, yielder slot, passer slot) at ``t_pass - lead``, or None."""
    table = scene_set.table
    test = scene_set.indices("test")
    ego_rows = scene_set.scene_rows[test, 0]
    row_of = {(int(table.track[r]), int(table.frame[r])): int(r) for r in ego_rows}
    scene_of_ego_row = {int(r): int(s) for r, s in zip(ego_rows, test)}
    found = []
    for c in conflicts:
        frame = c.t_pass - lead_frames
        hit = None
        for ego, other in ((c.yielder, c.passer), (c.passer, c.yielder)):
            r = row_of.get((ego, frame))
            r_other = row_of.get((other, frame))
            if r is None or r_other is None:
                continue
            s = scene_of_ego_row[r]
            slots = scene_set.scene_rows[s]
            where = np.flatnonzero(slots == r_other)
            if where.size:
                slot_y, slot_p = (0, int(where[0])) if ego == c.yielder else (int(where[0]), 0)
                hit = (s, slot_y, slot_p)
                break
        found.append(hit)
    return found


def auc(lower_is_positive: np.ndarray, other: np.ndarray) -> float:
    """``P(x_yielder < x_passer)`` with ties counted 1/2 (NaN if no pair)."""
    if lower_is_positive.size == 0:
        return float("nan")
    return float(np.mean((lower_is_positive < other) + 0.5 * (lower_is_positive == other)))


def yield_test(model, scene_set, samples_fn, config: YieldConfig = YieldConfig()) -> dict:
    """``yield.json``'s content for ``model`` (module docstring). ``samples_fn(indices) -> SceneSample`` gives
    the scenes with the model's ``u_des``."""
    conflicts = find_conflicts(scene_set, config)
    table = scene_set.table
    rng = np.random.default_rng(config.seed)

    @jax.jit
    def gammas(sample):
        ctx = model.encode_context(sample)
        p_mean, _ = model.prior(ctx)
        q_mean, _ = model.posterior(ctx, sample)
        return model.decode(ctx, sample, p_mean).gamma, model.decode(ctx, sample, q_mean).gamma

    result = {}
    for lead in config.leads_s:
        lead_frames = int(round(lead * FRAMES_PER_S))
        hits = _pair_scenes(scene_set, conflicts, lead_frames)
        keep = [(c, h) for c, h in zip(conflicts, hits) if h is not None]
        prior, posterior, arrival = [], [], []
        if keep:
            samples = samples_fn(np.array([h[0] for _, h in keep]))
            for k, (c, (_, sy, sp)) in enumerate(keep):
                one = jax.tree_util.tree_map(lambda x, k=k: jnp.asarray(x[k]), samples)
                g_prior, g_post = (np.asarray(g) for g in gammas(one))
                prior.append((g_prior[sy], g_prior[sp]))
                posterior.append((g_post[sy], g_post[sp]))
                frame = c.t_pass - lead_frames
                states = []
                for track in (c.yielder, c.passer):
                    r = np.flatnonzero((table.track == track) & (table.frame == frame))[0]
                    states.append(np.array([table.x[r], table.y[r], table.vx[r], table.vy[r]]))
                arrival.append((cv_arrival(states[0], c.point), cv_arrival(states[1], c.point)))
        prior, posterior, arrival = (np.asarray(a, np.float64).reshape(-1, 2) for a in (prior, posterior, arrival))
        # Heuristic: the later CV arrival yields -> the yielder "ranks lower" on -arrival.
        auc_prior = auc(prior[:, 0], prior[:, 1])
        boot = []
        for _ in range(config.bootstrap if len(prior) else 0):
            idx = rng.integers(0, len(prior), len(prior))
            boot.append(auc(prior[idx, 0], prior[idx, 1]))
        finite = np.isfinite(arrival).all(1)
        gap = np.full(len(arrival), np.inf)
        gap[finite] = np.abs(arrival[finite, 0] - arrival[finite, 1])
        genuine = gap <= config.genuine_window
        result[f"{lead:g}"] = {
            "n_pairs": int(len(prior)),
            "auc_prior": auc_prior,
            "auc_posterior": auc(posterior[:, 0], posterior[:, 1]),
            "auc_cv_arrival": auc(-arrival[:, 0], -arrival[:, 1]),
            "ci_low": float(np.percentile(boot, 2.5)) if boot else float("nan"),
            "ci_high": float(np.percentile(boot, 97.5)) if boot else float("nan"),
            "n_genuine": int(genuine.sum()),
            "auc_prior_genuine": auc(prior[genuine, 0], prior[genuine, 1]),
            "auc_cv_arrival_genuine": auc(-arrival[genuine, 0], -arrival[genuine, 1]),
        }
        # JSON has no NaN: an AUC over no pair is null.
        result[f"{lead:g}"] = {k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                               for k, v in result[f"{lead:g}"].items()}
    return result


def gamma_spread(gamma: np.ndarray, present: np.ndarray) -> dict:
    """SD of gamma across scenes, agents and z samples from ``gamma (S, K, N)`` (K z samples at T) and
    ``present (S, N)``: ``across_scenes`` = SD over scenes of the scene mean; ``across_agents`` = mean over
    scenes of the SD over present agents of the z-mean; ``across_z`` = mean over present agents of the SD over
    z samples."""
    g = np.asarray(gamma, np.float64)
    m = np.asarray(present, bool)
    z_mean = g.mean(1)  # (S, N)
    counts = m.sum(1)
    scene_mean = np.where(m, z_mean, 0.0).sum(1) / np.maximum(counts, 1)
    agent_sd = np.sqrt(np.where(m, (z_mean - scene_mean[:, None]) ** 2, 0.0).sum(1) / np.maximum(counts - 1, 1))
    z_sd = g.std(1, ddof=1) if g.shape[1] > 1 else np.zeros_like(z_mean)
    multi = counts > 1
    return {
        "n_scenes": int(g.shape[0]), "k": int(g.shape[1]), "mean": float(z_mean[m].mean()),
        "across_scenes": float(scene_mean[counts > 0].std(ddof=1)),
        "across_agents": float(agent_sd[multi].mean()) if multi.any() else float("nan"),
        "across_z": float(z_sd[m].mean()),
    }


def evaluate_yield(runs, cache, out, n_samples: int = 8, max_scenes: int = 0, seed: int = 0,
                   config: YieldConfig = YieldConfig()) -> dict:
    """``yield.json`` and ``gamma_spread.json`` for each run (in ``out``, or ``out/<run name>/`` for several)."""
    from pathlib import Path

    from training.data.cache import load_scene_set
    from training.eval_transformer import cache_settings, load_split, with_desired
    from training.run_folder import write_json
    from training.train_transformer import load_transformer

    out = Path(out)
    scene_set = load_scene_set(cache)
    settings = cache_settings(scene_set.metadata)
    reports = {}
    for run in runs:
        model = load_transformer(run)
        if model.config.direct_u:
            continue
        desired = model.config.desired

        def samples_fn(indices, desired=desired):
            samples = scene_set.samples(indices=indices)
            return samples if desired == settings["desired"] else with_desired(samples, desired, settings["desired_gain"], cache)

        report = yield_test(model, scene_set, samples_fn, config)
        test, _ = load_split(cache, "test", desired, max_scenes or 200, seed)
        draw = jax.jit(jax.vmap(lambda s, k, model=model: model.sample(k, s, n_samples).gamma))
        keys = jax.random.split(jax.random.PRNGKey(seed), test.present.shape[0])
        gamma = np.concatenate([np.asarray(draw(jax.tree_util.tree_map(lambda x, i=i: jnp.asarray(x[i:i + 256]), test),
                                                keys[i:i + 256])) for i in range(0, test.present.shape[0], 256)])
        spread = gamma_spread(gamma, test.present) | {"settings": dataclasses.asdict(config), "run": str(run)}
        folder = out if len(runs) == 1 else out / Path(run).name
        folder.mkdir(parents=True, exist_ok=True)
        write_json(folder / "yield.json", report)
        write_json(folder / "gamma_spread.json", spread)
        reports[str(run)] = {"yield": report, "gamma_spread": spread}
    return reports
