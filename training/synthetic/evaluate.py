"""Score a responsibility model on corridor data against the ground-truth law (the paper's Fig. 3, in numbers).

Per bin of the agents' relative x-distance ``dx = |px_1 - px_2|`` (equal-width bins over the data's range):

- ``gamma_w1``: 1-Wasserstein distance between the model's samples of gamma_1 (``samples_per_scene`` draws from
  p(gamma | s) for every scene in the bin) and the true law, whose CDF is the bin's average of the closed-form
  ``corridor_bimodal_density`` integrated on a fine grid (exact up to the grid, no sampling noise on that side).
- ``mode_mass``: fraction of the model's gamma_1 samples above 0.5 (mode 0: agent 1 less responsible, mean
  ``0.5 + skew``) and below it (mode 1). The truth is [0.5, 0.5] in every bin.
- ``u_w1``: W1 between the model's u_x of agent 1 (each gamma sample through the filter) and the true u_x of agent
  1 (fresh gamma from the law for the same scenes, through the same filter), both ``samples_per_scene`` per scene.

Headline numbers are means over bins (``gamma_w1_mean``, ``u_w1``) and the pooled ``mode_mass``. ``truth_filter``
counts the ground-truth filter solves that were re-solved / replaced by the safe fallback (``resp_env.filter``).
The model is any ``agents.model.ResponsibilityModel`` (``sample`` and ``filter_params``).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from resp_env.filter import FilterParams, batched_filter, default_bounds
from resp_env.gamma_laws import CorridorBimodalLaw, corridor_bimodal_density, corridor_relative_x, sample_corridor_bimodal
from resp_env.sample import SceneSample
from training.data.batching import num_scenes as dataset_size
from training.data.batching import take

GAMMA_GRID = np.linspace(-0.5, 1.5, 4001)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    n_bins: int = 6
    samples_per_scene: int = 8
    seed: int = 0
    chunk: int = 4096

    def __post_init__(self) -> None:
        for name in ("n_bins", "samples_per_scene", "chunk"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer; got {getattr(self, name)!r}")


@dataclasses.dataclass
class EvalResult:
    """``metrics`` (JSON-able) plus the arrays the plots need: ``dx (n,)``, ``gamma_model (n, K, N)``,
    ``u_model (n, K, N, 2)``, ``gamma_true (n, K, N)``, ``u_true (n, K, N, 2)``."""

    metrics: dict
    dx: np.ndarray
    gamma_model: np.ndarray
    u_model: np.ndarray
    gamma_true: np.ndarray
    u_true: np.ndarray


def w1_empirical(a: np.ndarray, b: np.ndarray) -> float:
    """1-Wasserstein distance between two 1-D empirical distributions (any sizes): the integral of |F_a - F_b|."""
    a, b = np.sort(np.ravel(a)), np.sort(np.ravel(b))
    points = np.sort(np.concatenate([a, b]))
    widths = np.diff(points)
    cdf_a = np.searchsorted(a, points[:-1], side="right") / a.size
    cdf_b = np.searchsorted(b, points[:-1], side="right") / b.size
    return float(np.sum(np.abs(cdf_a - cdf_b) * widths))


def w1_to_cdf(samples: np.ndarray, grid: np.ndarray, cdf: np.ndarray) -> float:
    """W1 between an empirical distribution and a distribution given by its CDF on ``grid`` (covering both)."""
    samples = np.sort(np.ravel(samples))
    emp = np.searchsorted(samples, grid, side="right") / samples.size
    return float(np.trapezoid(np.abs(emp - cdf), grid))


def true_gamma1_cdf(dx: np.ndarray, law: CorridorBimodalLaw, grid: np.ndarray = GAMMA_GRID) -> np.ndarray:
    """CDF of gamma_1 on ``grid`` for the mixture of the law over the scenes ``dx (n,)`` (their average)."""
    density = np.asarray(jax.vmap(lambda d: corridor_bimodal_density(jnp.asarray(grid), d, law))(jnp.asarray(dx)))
    mean_density = density.mean(axis=0)
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (mean_density[1:] + mean_density[:-1]) * np.diff(grid))])
    return cdf / cdf[-1]


def _repeat(samples: SceneSample, k: int) -> SceneSample:
    return jax.tree.map(lambda a: np.repeat(np.asarray(a), k, axis=0), samples)


def _in_chunks(fn, keys: jax.Array, samples: SceneSample, chunk: int):
    """Apply a jitted ``fn(keys, samples)`` over chunks of a fixed size (last chunk padded, then trimmed)."""
    n = dataset_size(samples)
    outs = []
    size = min(chunk, n)
    for start in range(0, n, size):
        index = np.arange(start, start + size) % n
        out = jax.device_get(fn(keys[index], take(samples, index)))
        count = min(size, n - start)
        outs.append(jax.tree.map(lambda a: np.asarray(a)[:count], out))
    return jax.tree.map(lambda *parts: np.concatenate(parts), *outs)


def sample_model(model, samples: SceneSample, key: jax.Array, k: int, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """``k`` draws per scene from the model's prior path: ``gamma (n, k, N)``, ``u_hat (n, k, N, 2)``."""
    n = dataset_size(samples)

    @eqx.filter_jit
    def fn(keys, batch):
        prediction = jax.vmap(lambda kk, s: model.sample(kk, s, k))(keys, batch)
        return prediction.gamma, prediction.u_hat

    return _in_chunks(fn, jax.random.split(key, n), samples, max(1, chunk // k))


def sample_truth(
    samples: SceneSample, law: CorridorBimodalLaw, params: FilterParams, key: jax.Array, k: int, chunk: int = 4096
) -> tuple[np.ndarray, np.ndarray, dict]:
    """``k`` fresh draws per scene from the true law and their Problem-2 controls: ``(n, k, N)``, ``(n, k, N, 2)``,
    and the filter's report on those solves (``filter_resolved`` / ``filter_fallback``: how many were re-solved /
    replaced by the safe fallback, ``resp_env.filter``)."""
    n = dataset_size(samples)

    @jax.jit
    def fn(keys, batch):
        gamma = jax.vmap(lambda kk, s: sample_corridor_bimodal(kk, s, law)[0])(keys, batch.states)
        lower, upper = default_bounds(batch.states.shape[1], params, batch.states.dtype)
        shape = (keys.shape[0],) + lower.shape
        res = batched_filter(batch.u_des, batch.states, gamma, batch.present, batch.radii, params,
                             jnp.broadcast_to(lower, shape), jnp.broadcast_to(upper, shape))
        return gamma, res.u, res.diagnostics.resolved, res.diagnostics.fallback

    gamma, u, resolved, fallback = _in_chunks(fn, jax.random.split(key, n * k), _repeat(samples, k), chunk)
    report = {"filter_resolved": int(resolved.sum()), "filter_fallback": int(fallback.sum()), "filter_solves": int(n * k)}
    return gamma.reshape(n, k, -1), u.reshape(n, k, -1, 2), report


def bin_edges(dx: np.ndarray, n_bins: int) -> np.ndarray:
    return np.linspace(float(dx.min()), float(dx.max()) + 1e-9, n_bins + 1)


def evaluate_synthetic(
    model, samples: SceneSample, law: CorridorBimodalLaw = CorridorBimodalLaw(), config: EvalConfig = EvalConfig()
) -> EvalResult:
    """Metrics of ``model`` on corridor ``samples`` (a batched ``SceneSample``); see the module docstring."""
    k = config.samples_per_scene
    key_model, key_true = jax.random.split(jax.random.PRNGKey(config.seed))
    gamma_m, u_m = sample_model(model, samples, key_model, k, config.chunk)
    gamma_t, u_t, truth_filter = sample_truth(samples, law, model.filter_params, key_true, k, config.chunk)
    dx = np.asarray(corridor_relative_x(jnp.asarray(samples.states)))
    edges = bin_edges(dx, config.n_bins)
    which = np.clip(np.digitize(dx, edges) - 1, 0, config.n_bins - 1)
    per_bin = []
    for b in range(config.n_bins):
        rows = which == b
        if not rows.any():
            continue
        g1 = gamma_m[rows, :, 0]
        per_bin.append({
            "dx_low": edges[b], "dx_high": edges[b + 1], "n_scenes": int(rows.sum()),
            "gamma_w1": w1_to_cdf(g1, GAMMA_GRID, true_gamma1_cdf(dx[rows], law)),
            "mode_mass": [float(np.mean(g1 > 0.5)), float(np.mean(g1 <= 0.5))],
            "u_w1": w1_empirical(u_m[rows, :, 0, 0], u_t[rows, :, 0, 0]),
        })
    g1_all = gamma_m[:, :, 0]
    metrics = {
        "gamma_w1_mean": float(np.mean([b["gamma_w1"] for b in per_bin])),
        "mode_mass": [float(np.mean(g1_all > 0.5)), float(np.mean(g1_all <= 0.5))],
        "u_w1": float(np.mean([b["u_w1"] for b in per_bin])),
        "u_w1_pooled": w1_empirical(u_m[:, :, 0, 0], u_t[:, :, 0, 0]),
        "gamma_w1_pooled": w1_to_cdf(g1_all, GAMMA_GRID, true_gamma1_cdf(dx, law)),
        "per_bin": per_bin,
        "n_scenes": int(dx.size),
        "samples_per_scene": k,
        "eval_seed": config.seed,
        "truth_filter": truth_filter,
    }
    return EvalResult(metrics, dx, gamma_m, u_m, gamma_t, u_t)
