"""Training of the transformer responsibility CVAE (and its direct-u variant).

The loop is the shared one (``training.train.train``) with the shared ELBO (``training.losses.make_elbo_loss``,
beta annealed by ``KLSchedule``); what is specific here is the model and data parallelism: parameters are
replicated and every batch is sharded over all visible devices (``training.sharding``), so the same jitted step
runs on one or many devices.

``synthetic_scene_samples`` builds a small, physically consistent ``SceneSample`` batch (constant-acceleration
agents, desired policy = constant acceleration) for tests and benchmarks without recorded data.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Callable, Iterator

import jax
import numpy as np

from agents.checkpoint import load_run_model
from agents.config import DictConfig
from agents.transformer_cvae import TransformerCVAE, TransformerCVAEConfig
from resp_env.desired import DesiredContext
from resp_env.dynamics import DEFAULT_DT
from resp_env.sample import SceneSample
from training.losses import KLSchedule, RolloutFn, make_elbo_loss, with_rollout_loss
from training.transformer.rollout import RolloutConfig, model_policy, rollout_scene
from training.sharding import data_mesh, replicate, shard_batch
from training.train import TrainConfig, TrainResult, epoch_batches, train

@dataclasses.dataclass(frozen=True)
class TransformerTrainConfig(DictConfig):
    """How a ``TransformerCVAE`` is trained (the model itself is ``TransformerCVAEConfig``); recorded in
    ``config.json``. Paper defaults (Sec. V-B): batch 32, lr 1e-3, 100 epochs, beta annealing.

    ``beta_*`` define the KL anneal (``training.losses.KLSchedule``: kind, maximum, start and length in steps);
    ``kl_free_nats`` is a per-agent floor on the KL (AgentFormer uses 2.0). ``max_steps > 0`` is the exact total
    number of optimisation steps (the run stops there even mid-epoch). ``output_bias``: initial bias of the gamma
    head (``TransformerCVAE``). ``quick()`` is the CPU-sized schedule that goes with ``TransformerCVAEConfig.quick``.
    """

    batch_size: int = 32
    learning_rate: float = 1e-3
    epochs: int = 100
    max_steps: int = 0  # 0: no cap beyond epochs
    seed: int = 0
    beta_schedule: str = "linear"
    beta_max: float = 1.0
    beta_start: int = 0
    beta_length: int = 2000
    kl_free_nats: float = 0.0
    output_bias: float = 0.0

    def __post_init__(self) -> None:
        for name in ("batch_size", "epochs"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be a positive integer; got {getattr(self, name)!r}")
        if not isinstance(self.max_steps, int) or self.max_steps < 0:
            raise ValueError(f"max_steps must be an integer >= 0; got {self.max_steps!r}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0; got {self.learning_rate!r}")

    @staticmethod
    def quick(**overrides: Any) -> "TransformerTrainConfig":
        """A schedule that trains in minutes on 2 CPU cores."""
        base = dict(epochs=4, max_steps=800, beta_length=400, kl_free_nats=0.5)
        base.update(overrides)
        return TransformerTrainConfig(**base)


# The filter objective a model on the ``conflict_point`` kind trains with unless ``--objective`` says otherwise
# (issue 34 item 3, docs/results.md "The same recipe under along_track"): on MA and GL it keeps the counterfactual
# replays on their routes as constraint_only does, predicts better than both other objectives at 3 s, and the oracle
# ranks the recorded yielder as well as under the paper's (window AUC 0.78-0.90 against 0.73-0.91). The other kinds
# keep the paper's objective, on which their recipes were measured.
CONFLICT_POINT_OBJECTIVE = "along_track"

# The recommended configuration: what ``resp train transformer --data CACHE --out RUN`` trains (on top of
# ``TransformerCVAEConfig.quick()``), with the causal ``free_flow`` desired policy (its speed profile fitted on the
# cache's train split, ``training.data.free_flow``; written to RUN/free_flow.json). See docs/results.md for its
# measured tables and wall time. ``model``: TransformerCVAEConfig fields; ``cbf``: CBFParams fields of the model's
# filter; ``train``: TransformerTrainConfig fields.
RECOMMENDED: dict = {
    "model": {"desired": "free_flow", "activation": "exp"},
    "cbf": {"kind": "collision_cone_horizon", "alpha": 1.0, "horizon_s": 3.0},
    "train": {"output_bias": 3.0, "learning_rate": 3e-3, "max_steps": 300},
}


@dataclasses.dataclass(frozen=True)
class RolloutLoss:
    """The optional multi-step training term: ``weight`` (per metre of average displacement) times the ADE of a
    ``horizon``-step autoregressive rollout (z from the prior at every step, as in evaluation; filter and
    dynamics in the loop, differentiated through the filter's implicit gradient) against ``sample.future``.
    ``rollout`` must use the model's desired policy; ``remat`` recomputes each step in the backward pass."""

    weight: float
    horizon: int
    rollout: RolloutConfig
    remat: bool = True

    def to_dict(self) -> dict:
        return {"weight": self.weight, "horizon": self.horizon, "rollout": self.rollout.to_dict(), "remat": self.remat}


def rollout_positions(settings: RolloutLoss) -> RolloutFn:
    """``(model, sample, key) -> positions (horizon, N, 2)`` for ``training.losses.with_rollout_loss``."""

    def rollout(model: TransformerCVAE, sample: SceneSample, key: jax.Array) -> jax.Array:
        result = rollout_scene(model_policy(model), sample, key, settings.horizon, settings.rollout, settings.remat)
        return result.positions

    return rollout


def make_transformer_loss(
    config: TransformerCVAEConfig, training: TransformerTrainConfig, rollout_loss: RolloutLoss | None = None
):
    """The ELBO with ``training``'s KL schedule, plus the rollout term when ``rollout_loss`` is given."""
    loss = make_elbo_loss(kl_schedule(training), training.kl_free_nats)
    if rollout_loss is None:
        return loss
    if rollout_loss.rollout.desired.spec != config.desired:
        raise ValueError(
            f"rollout loss desired policy {rollout_loss.rollout.desired.spec!r} differs from the model's {config.desired!r}"
        )
    return with_rollout_loss(loss, rollout_positions(rollout_loss), rollout_loss.weight, rollout_loss.horizon)


def initial_model(
    config: TransformerCVAEConfig, training: TransformerTrainConfig, init_from: str | Path | None
) -> TransformerCVAE:
    """A fresh model from ``config`` (seed and output bias from ``training``), or the parameters of the run
    ``init_from``, whose model config must equal ``config`` (the training settings may differ)."""
    if init_from is None:
        return TransformerCVAE(config, jax.random.PRNGKey(training.seed), training.output_bias)
    loaded = load_transformer(init_from)
    old, new = loaded.config.to_dict(), config.to_dict()
    differ = sorted(k for k in new if old.get(k) != new[k])
    if differ:
        raise ValueError(
            f"cannot initialise from {init_from}: its model differs in {', '.join(f'{k} ({old.get(k)!r} vs {new[k]!r})' for k in differ)}"
        )
    return loaded


def kl_schedule(config: TransformerTrainConfig) -> KLSchedule:
    return KLSchedule(kind=config.beta_schedule, beta_max=config.beta_max, start=config.beta_start, length=config.beta_length)


def train_config(config: TransformerTrainConfig, progress: bool = True) -> TrainConfig:
    return TrainConfig(
        epochs=config.epochs, batch_size=config.batch_size, learning_rate=config.learning_rate, seed=config.seed,
        grad_clip=1.0, progress=progress, max_steps=config.max_steps,
    )


def sharded_batches(data: SceneSample, config: TransformerTrainConfig, mesh) -> Callable[[int], Iterator[SceneSample]]:
    """A ``training.train`` batch source: the shared shuffled full batches (``training.train.epoch_batches``), each
    sharded over ``mesh`` along the batch axis (the loop itself stops at ``max_steps``)."""
    source = epoch_batches(data, config.batch_size, config.seed)

    def batches(epoch: int) -> Iterator[SceneSample]:
        for batch in source(epoch):
            yield shard_batch(batch, mesh)

    return batches


def train_transformer(
    config: TransformerCVAEConfig,
    training: TransformerTrainConfig,
    data: SceneSample,
    run_dir: str | Path,
    *,
    devices: list | None = None,
    progress: bool = True,
    run_info: dict | None = None,
    rollout_loss: RolloutLoss | None = None,
    init_from: str | Path | None = None,
    resume: bool = False,
) -> TrainResult:
    """Train a ``TransformerCVAE`` on a batched host ``SceneSample`` with the shared loop (``training.train``) and
    ELBO (``training.losses``), data-parallel over ``devices`` (default: all visible). Writes the run folder
    (``config.json``, ``metrics.jsonl``, ``loss.png``, ``model.eqx`` + ``model.json``) and returns the result.

    ``training.batch_size`` must be a multiple of the device count. ``rollout_loss``: add the multi-step rollout
    term (``RolloutLoss``; default: the ELBO alone). ``init_from``: start from that run's parameters
    (``initial_model``). Both are recorded in ``config.json``'s run info.
    """
    mesh = data_mesh(devices)
    n_devices = mesh.devices.size
    if training.batch_size % n_devices:
        raise ValueError(f"batch size {training.batch_size} is not a multiple of the {n_devices} devices")
    loss = make_transformer_loss(config, training, rollout_loss)
    model = replicate(initial_model(config, training, init_from), mesh)
    info = {"n_devices": n_devices, "training": training.to_dict(), **(run_info or {})}
    if rollout_loss is not None:
        info["rollout_loss"] = rollout_loss.to_dict()
    if init_from is not None:
        info["init_from"] = str(Path(init_from).resolve())
    return train(
        model, loss, data, train_config(training, progress), run_dir,
        batches=sharded_batches(data, training, mesh), run_info=info, resume=resume,
    )


def load_transformer(run_dir: str | Path) -> TransformerCVAE:
    """The final model of a training run folder (``<run>/model.eqx`` + ``model.json``)."""
    return load_run_model(run_dir, TransformerCVAE, "transformer training")


# ---------------------------------------------------------------------------------------------------------------
# synthetic data for tests and benchmarks
def synthetic_scene_samples(
    seed: int,
    n_scenes: int,
    n_agents: int = 4,
    history: int = 10,
    horizon: int = 10,
    n_present: int | None = None,
    dt: float = DEFAULT_DT,
) -> SceneSample:
    """Constant-acceleration agents on parallel lanes, as a batched numpy ``SceneSample``.

    Each agent keeps a random acceleration ``a`` (|a| <= 0.5 m/s^2) over history and future; ``u = u_des = a``,
    ``desired.recent_accel = a``, yaw rate from ``a``. The first ``n_present`` slots (default all) are present.
    """
    rng = np.random.default_rng(seed)
    n_present = n_agents if n_present is None else n_present
    shape = (n_scenes, n_agents)
    # One lane per slot, 6 m apart, all heading roughly +x: the CBF stays inactive, so ``u`` is reproducible by
    # the filter with a large gamma.
    lane = rng.permutation(np.arange(n_agents))[None, :] * 6.0 + rng.uniform(-0.5, 0.5, shape)
    p_now = np.stack([rng.uniform(-20, 20, shape), lane], axis=-1)
    p_now = p_now - p_now[:, :1]  # ego-centred frame
    v_now = np.stack([rng.uniform(3.0, 6.0, shape), rng.uniform(-0.3, 0.3, shape)], axis=-1)
    accel = rng.uniform(-0.5, 0.5, shape + (2,))
    t_hist = (np.arange(history) - (history - 1)) * dt  # ..., -dt, 0
    t_fut = np.arange(1, horizon + 1) * dt
    pos_h = p_now[None] + v_now[None] * t_hist[:, None, None, None] + 0.5 * accel[None] * t_hist[:, None, None, None] ** 2
    vel_h = v_now[None] + accel[None] * t_hist[:, None, None, None]
    pos_f = p_now[None] + v_now[None] * t_fut[:, None, None, None] + 0.5 * accel[None] * t_fut[:, None, None, None] ** 2
    psi = np.arctan2(vel_h[..., 1], vel_h[..., 0])
    hist = np.concatenate([np.zeros(pos_h.shape[:-1] + (1,)), pos_h, vel_h, psi[..., None]], axis=-1)
    hist = np.moveaxis(hist, 0, 1)  # (B, T, N, 6)
    present = np.zeros(shape, bool)
    present[:, :n_present] = True
    hist_mask = np.broadcast_to(present[:, None, :], (n_scenes, history, n_agents)).copy()
    hist = np.where(hist_mask[..., None], hist, 0.0)
    states = np.concatenate([p_now, v_now], axis=-1)
    speed_sq = np.maximum(np.sum(v_now**2, -1), 1e-6)
    yaw_rate = (v_now[..., 0] * accel[..., 1] - v_now[..., 1] * accel[..., 0]) / speed_sq
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    desired = DesiredContext(
        desired_speed=f32(np.sqrt(speed_sq)),
        heading=f32(np.arctan2(v_now[..., 1], v_now[..., 0])),
        recent_accel=f32(accel),
        yaw_rate=f32(yaw_rate),
    )
    zeros_n = np.zeros(shape, np.float32)
    return SceneSample(
        history=f32(hist),
        history_mask=hist_mask,
        states=f32(np.where(present[..., None], states, 0.0)),
        present=present,
        radii=np.full(shape, 1.0, np.float32),
        u=f32(np.where(present[..., None], accel, 0.0)),
        u_des=f32(np.where(present[..., None], accel, 0.0)),
        desired=desired,
        future=f32(np.moveaxis(pos_f, 0, 1)),
        future_mask=np.broadcast_to(present[:, None, :], (n_scenes, horizon, n_agents)).copy(),
        gamma_true=zeros_n,
        gamma_known=np.zeros(shape, bool),
        ego_origin=np.zeros((n_scenes, 2), np.float32),
        ego_yaw=np.zeros((n_scenes,), np.float32),
    )
