"""Does gamma mean responsibility? The yield test of ``resp eval transformer --yield`` (``yield.json``).

Conflicts and their labels are ``training.oracle.conflicts`` (one definition, shared with ``resp eval oracle``): the
crossing pairs of the test split that pass the label rules, and their pair scenes at each lead ``t_pass - L``
(a cached scene holding both agents, else one built for the pair). ``yield.json`` records the label rules and
the count each removes (``labels``), then per lead L (1, 2, 3, 4 s) and for the window ``window_1_4`` (gamma
averaged over the leads 1-4 s at which the pair is observed):

- ``auc_prior``: AUC with which the model's gamma at the prior mean ranks the yielder as the more responsible
  (lower gamma): ``P(gamma_yielder < gamma_passer)``, ties 1/2; ``auc_posterior``: the same at the posterior
  mean (which sees the recorded control at that time);
- ``auc_cv_arrival``: the kinematic heuristic "the later constant-velocity arrival yields" on the same pairs
  (arrival time = distance to the conflict point / current speed; inf below 0.1 m/s; in the window the
  arrivals, capped at ``ARRIVAL_CAP_S``, are averaged over the leads);
- ``ci_low, ci_high``: bootstrap 95% interval of ``auc_prior`` (resampled pairs);
- genuine conflicts: pairs whose constant-velocity arrival times are within ``genuine_window`` (1 s):
  ``n_genuine``, ``auc_prior_genuine``, ``auc_cv_arrival_genuine``;
- ``n_built``: pair scenes built because no cached scene held both agents.

Where the recordings are synthetic with ground truth (``training.data.synthetic_intersection``: a ``true_gamma/``
file beside every track file), every block also scores the model against the true gammas: ``auc_true`` (the
recorded yielder has the lower true gamma: how far the simulated order follows gamma), ``auc_prior_vs_true`` /
``auc_posterior_vs_true`` (the model's gamma ranks the agent with the lower *true* gamma as the more responsible,
``P(gamma_model[true lower] < gamma_model[true higher])``, ties 1/2), and ``truth_decisive`` repeats the
blocks over the pairs whose true gammas are ``DECISIVE_RATIO`` (3x) or more apart: one agent of each class of the
law, where gamma, not the arrival, should decide.

``gamma_spread`` reports the standard deviation of gamma across scenes (of the scene-mean), across agents within
a scene (of the z-mean) and across z samples (per agent), on random test scenes.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from training.oracle.conflicts import ConflictRules, cv_arrival, find_candidates, pair_samples, yield_conflicts
from training.data.synthetic_intersection import true_gamma_table
from training.data.cache import load_scene_set
from training.data.loading import load_split, with_desired
from training.run_folder import write_json
from training.transformer.train import load_transformer

FRAMES_PER_S = 10
WINDOW = "window_1_4"
WINDOW_LEADS_S = (1.0, 2.0, 3.0, 4.0)
ARRIVAL_CAP_S = 60.0
# Pairs whose true gammas are at least this far apart (``truth_decisive``): the synthetic law's two classes are
# 10x or more apart, gammas of one class at most 3x (``resp_env.gamma_laws.PriorityRoadLaw``).
DECISIVE_RATIO = 3.0
TRUTH_DECISIVE = "truth_decisive"


@dataclasses.dataclass(frozen=True)
class YieldConfig:
    rules: ConflictRules = ConflictRules()
    genuine_window: float = 1.0
    bootstrap: int = 1000
    seed: int = 0

    @property
    def leads_s(self) -> tuple[float, ...]:
        return self.rules.leads_s


def find_conflicts(scene_set, config: YieldConfig = YieldConfig(), split: str | None = "test"):
    """The crossing candidates of ``split`` before the label rules (``training.oracle.conflicts.find_candidates``)."""
    return find_candidates(scene_set, config.rules, split)


def auc(lower_is_positive: np.ndarray, other: np.ndarray) -> float:
    """``P(x_yielder < x_passer)`` with ties counted 1/2 (NaN if no pair)."""
    if lower_is_positive.size == 0:
        return float("nan")
    return float(np.mean((lower_is_positive < other) + 0.5 * (lower_is_positive == other)))


def _null_nan(d: dict) -> dict:
    """JSON has no NaN: an AUC over no pair is null."""
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in d.items()}


def score_pairs(per_lead: dict, n_conflicts: int, config: YieldConfig = YieldConfig(), names=("prior", "posterior")) -> dict:
    """AUCs per lead and over the window. ``per_lead[lead_s]``: a dict with ``keep (K,)`` (indices into the
    ``n_conflicts`` conflicts), ``arrivals (K, 2)``, ``gamma``: ``{name: (K, 2)}`` gamma of (yielder, passer)
    and optionally ``n_built``; the first of ``names`` gets the bootstrap interval. Shared by the yield test and
    the oracle."""
    rng = np.random.default_rng(config.seed)
    result = {}

    def block(g: dict, arrival: np.ndarray, extra: dict) -> dict:
        first = g[names[0]]
        boot = [auc(first[idx, 0], first[idx, 1]) for idx in
                (rng.integers(0, len(first), len(first)) for _ in range(config.bootstrap if len(first) else 0))]
        finite = np.isfinite(arrival).all(1)
        gap = np.full(len(arrival), np.inf)
        gap[finite] = np.abs(arrival[finite, 0] - arrival[finite, 1])
        genuine = gap <= config.genuine_window
        out = {"n_pairs": int(len(first))}
        for name in names:
            out[f"auc_{name}"] = auc(g[name][:, 0], g[name][:, 1])
        out |= {
            "auc_cv_arrival": auc(-arrival[:, 0], -arrival[:, 1]),
            "ci_low": float(np.percentile(boot, 2.5)) if boot else float("nan"),
            "ci_high": float(np.percentile(boot, 97.5)) if boot else float("nan"),
            "n_genuine": int(genuine.sum()),
            f"auc_{names[0]}_genuine": auc(first[genuine, 0], first[genuine, 1]),
            "auc_cv_arrival_genuine": auc(-arrival[genuine, 0], -arrival[genuine, 1]),
        } | extra
        return _null_nan(out)

    sums = {name: np.zeros((n_conflicts, 2)) for name in names}
    arrival_sum = np.zeros((n_conflicts, 2))
    counts = np.zeros(n_conflicts)
    for lead, entry in per_lead.items():
        keep = np.asarray(entry["keep"], int)
        g = {name: np.asarray(entry["gamma"][name], np.float64).reshape(-1, 2) for name in names}
        arrival = np.asarray(entry["arrivals"], np.float64).reshape(-1, 2)
        result[f"{lead:g}"] = block(g, arrival, {"n_built": int(entry.get("n_built", 0))})
        if lead in WINDOW_LEADS_S and len(keep):
            for name in names:
                sums[name][keep] += g[name]
            arrival_sum[keep] += np.minimum(arrival, ARRIVAL_CAP_S)
            counts[keep] += 1
    seen = counts > 0
    window = {name: sums[name][seen] / counts[seen, None] for name in names}
    result[WINDOW] = block(window, arrival_sum[seen] / counts[seen, None],
                           {"leads_s": [lead for lead in per_lead if lead in WINDOW_LEADS_S]})
    return result


def yield_test(model, scene_set, samples_fn, config: YieldConfig = YieldConfig(), split: str | None = "test") -> dict:
    """``yield.json``'s content for ``model`` (module docstring). ``samples_fn(samples) -> SceneSample`` gives
    the pair scenes with the model's ``u_des``."""

    labels = yield_conflicts(scene_set, config.rules, split)
    truth = true_gamma_table(scene_set.table)

    @jax.jit
    def gammas(sample):
        ctx = model.encode_context(sample)
        p_mean, _ = model.prior(ctx)
        q_mean, _ = model.posterior(ctx, sample)
        return model.decode(ctx, sample, p_mean).gamma, model.decode(ctx, sample, q_mean).gamma

    per_lead = {}
    for lead in config.leads_s:
        pairs = pair_samples(scene_set, labels.conflicts, lead, split)
        prior, posterior = [], []
        if len(pairs.keep):
            samples = samples_fn(pairs.samples)
            for k, (sy, sp) in enumerate(pairs.slots):
                one = jax.tree_util.tree_map(lambda x, k=k: jnp.asarray(x[k]), samples)
                g_prior, g_post = (np.asarray(g) for g in gammas(one))
                prior.append((g_prior[sy], g_prior[sp]))
                posterior.append((g_post[sy], g_post[sp]))
        per_lead[lead] = {"keep": pairs.keep, "arrivals": pairs.arrivals, "n_built": pairs.n_built,
                          "gamma": {"prior": prior, "posterior": posterior}}
    return {"labels": labels.to_json()} | score_with_truth(per_lead, labels, truth, config, ("prior", "posterior"))


def score_with_truth(per_lead: dict, labels, truth: np.ndarray | None, config: YieldConfig, names: tuple[str, ...]) -> dict:
    """``score_pairs`` of ``names``; where ``truth`` ``(K_tracks,)`` holds the true gammas (a synthetic dataset),
    also ``true`` and ``<name>_vs_true`` in every block, and ``truth_decisive``: the same blocks over the pairs
    whose true gammas are at least ``DECISIVE_RATIO`` apart (pairs of one class of the law differ by less: their
    order is the arrival's, not gamma's). Shared by the yield test and the oracle."""
    if truth is None:
        return score_pairs(per_lead, len(labels.conflicts), config, names)
    for entry in per_lead.values():
        keep = np.asarray(entry["keep"], int)
        true = np.array([[truth[labels.conflicts[i].yielder], truth[labels.conflicts[i].passer]] for i in keep]).reshape(-1, 2)
        entry["gamma"] |= {"true": true} | _ordered_by_truth(entry["gamma"], true, names)
    scored = names + ("true",) + tuple(f"{name}_vs_true" for name in names)
    report = score_pairs(per_lead, len(labels.conflicts), config, scored)
    decisive = {}
    for lead, entry in per_lead.items():
        true = entry["gamma"]["true"]
        far = np.abs(np.log(true[:, 0]) - np.log(true[:, 1])) >= np.log(DECISIVE_RATIO)
        decisive[lead] = {"keep": np.asarray(entry["keep"], int)[far], "arrivals": np.asarray(entry["arrivals"]).reshape(-1, 2)[far],
                          "n_built": entry.get("n_built", 0),
                          "gamma": {k: np.asarray(v, np.float64).reshape(-1, 2)[far] for k, v in entry["gamma"].items()}}
    report[TRUTH_DECISIVE] = {"ratio_min": DECISIVE_RATIO} | score_pairs(decisive, len(labels.conflicts), config, scored)
    return report


def lead_keys(report: dict) -> list[float]:
    """The leads (s) of a yield report's per-lead blocks (not the window, not ``truth_decisive``), sorted."""
    return sorted(float(k) for k in report if k not in (WINDOW, TRUTH_DECISIVE))


def _ordered_by_truth(gamma: dict, true: np.ndarray, names: tuple[str, ...]) -> dict:
    """``{name_vs_true: (K, 2)}``: each pair's model gammas reordered so that column 0 is the agent with the lower
    true gamma (the yield AUC of these is the AUC against the ground truth)."""
    swap = true[:, 0] > true[:, 1]
    out = {}
    for name in names:
        g = np.asarray(gamma[name], np.float64).reshape(-1, 2)
        out[f"{name}_vs_true"] = np.where(swap[:, None], g[:, ::-1], g)
    return out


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
                   config: YieldConfig = YieldConfig(), split: str = "test") -> dict:
    """``yield.json`` and ``gamma_spread.json`` for each run (in ``out``, or ``out/<run name>/`` for several), over
    the conflicts and scenes of ``split`` (``"test"``, or ``"all"``: the whole cache)."""
    from pathlib import Path

    out = Path(out)
    scene_set = load_scene_set(cache)
    reports = {}
    for run in runs:
        model = load_transformer(run)
        if model.config.direct_u:
            continue
        desired = model.desired  # the model judged with the desired policy it was trained with

        def samples_fn(samples, desired=desired):
            return with_desired(samples, desired)

        report = yield_test(model, scene_set, samples_fn, config, None if split == "all" else split)
        report["split"] = split
        test = with_desired(load_split(cache, split, None, max_scenes or 200, seed)[0], desired)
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


__all__ = ["TRUTH_DECISIVE", "WINDOW", "YieldConfig", "auc", "cv_arrival", "evaluate_yield", "find_conflicts", "gamma_spread",
           "lead_keys", "score_pairs", "score_with_truth", "yield_test"]
