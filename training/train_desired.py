"""Training of the ego-only desired model (``agents.desired_model``): ``resp train desired``.

Loss: every present agent of a training scene is rolled out ALONE with the model for
``config.rollout_horizon`` steps (``DesiredModel.free_rollout``) and the loss is its average displacement (m)
against the recorded future (steps where ``future_mask`` holds): the multi-step free-motion error, so the model
learns how drivers on their own damp or keep their acceleration, not only the next control. It starts as
constant acceleration (zero-initialised last layer). The loop is the shared one (``training.train``).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp

from agents.desired_model import DesiredModel, DesiredModelConfig
from resp_env.sample import SceneSample
from training.train import TrainConfig, TrainResult, epoch_batches, train



def free_motion_ade(model: DesiredModel, sample: SceneSample, horizon: int) -> tuple[jax.Array, jax.Array]:
    """Sum of displacements and count of (step, agent) terms of one scene's free-motion rollout."""
    pos = model.free_rollout(sample.history, sample.history_mask, horizon)
    mask = sample.future_mask[:horizon] & sample.present[None]
    # sqrt(. + 1e-12): stationary agents are predicted exactly, and |x| has no gradient at 0
    err = jnp.sqrt(jnp.sum((pos - sample.future[:horizon]) ** 2, axis=-1) + 1e-12)
    return jnp.sum(jnp.where(mask, err, 0.0)), jnp.sum(mask)


def make_desired_loss(config: DesiredModelConfig):
    def loss(model: DesiredModel, batch: SceneSample, key, step):
        total, count = jax.vmap(lambda s: free_motion_ade(model, s, config.rollout_horizon))(batch)
        ade = jnp.sum(total) / jnp.maximum(jnp.sum(count), 1)
        return ade, {"free_ade": ade}

    return loss


def train_desired(config: DesiredModelConfig, data: SceneSample, run_dir: str | Path, *, progress: bool = True,
                  run_info: dict | None = None) -> TrainResult:
    """Train a ``DesiredModel`` on a batched host ``SceneSample``; writes the run folder like every resp run
    (``config.json``, ``metrics.jsonl``, ``loss.png``, ``model.eqx`` + ``model.json``)."""
    n = int(data.present.shape[0])
    per_epoch = max(n // config.batch_size, 1)
    epochs = max(1, -(-config.max_steps // per_epoch))
    steps_per_epoch = -(-config.max_steps // epochs)
    source = epoch_batches(data, config.batch_size, config.seed)

    def batches(epoch):
        for i, batch in enumerate(source(epoch)):
            if i >= steps_per_epoch:
                return
            yield batch

    train_cfg = TrainConfig(epochs=epochs, batch_size=config.batch_size, learning_rate=config.learning_rate,
                            seed=config.seed, grad_clip=1.0, progress=progress)
    model = DesiredModel(config, jax.random.PRNGKey(config.seed))
    return train(model, make_desired_loss(config), data, train_cfg, run_dir, batches=batches,
                 run_info={"model": "desired_mlp", **(run_info or {})})
