"""The generic training loop shared by the responsibility CVAEs (MLP here, the transformer later).

Protocol (nothing model-specific in here):

- ``model``: any Equinox module; its inexact arrays are trained. For the final ``model.eqx``/``model.json`` it
  must follow ``agents.checkpoint``'s protocol (``KIND``, ``config.to_dict()``, ``from_config``).
- ``loss_fn(model, batch, key, step) -> (loss (), aux: dict[str, scalar])``: ``batch`` is a ``SceneSample``
  with a leading batch axis, ``key`` a fresh PRNG key per step, ``step`` the global step (an int32 array, for
  schedules). ``training.losses.make_elbo_loss`` makes one.
- ``data``: a batched ``SceneSample`` of host (numpy) arrays. ``batches(epoch) -> Iterable[SceneSample]`` cuts an
  epoch into batches of one fixed shape (default ``epoch_batches``: ``training.data.batching.SceneBatches``,
  shuffled by ``(seed, epoch)``, ``len // batch_size`` full batches, so the jitted step compiles once).

Behaviour: optax Adam (``learning_rate``, optional global-norm clipping); a tqdm bar with the running loss terms;
a NaN guard (a step whose loss or gradient is not finite is skipped; after ``max_bad_steps`` such steps training
stops with ``TrainingDiverged``); deterministic randomness (shuffling from ``(seed, epoch)``, step keys from ``fold_in(seed, step)``,
so a resumed run repeats an uninterrupted one); a resumable checkpoint after every
``checkpoint_every`` epochs; the run folder's ``config.json``, ``metrics.jsonl`` and ``loss.png``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import equinox as eqx
import jax
import jax.numpy as jnp
import optax
from tqdm.auto import tqdm

from agents.checkpoint import save_model
from resp_env.sample import SceneSample
from training.data.batching import SceneBatches, num_scenes
from resp_env.file_format import FileFormatError, check_header, check_readable
from training.progress import phase
from training.run_folder import atomic_write_bytes, plot_loss_curves, read_json, write_json, write_jsonl

STATE_FORMAT = "resp-train-state"
STATE_FORMAT_VERSION = 1
LENGTH_FIELDS = ("epochs", "max_steps", "progress")  # a resumed run may be longer (or show no bar)


class TrainingDiverged(RuntimeError):
    """Raised when more than ``max_bad_steps`` steps had a non-finite loss or gradient."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of one run (recorded in ``config.json``)."""

    epochs: int = 40
    batch_size: int = 64
    learning_rate: float = 1e-3
    seed: int = 0
    max_bad_steps: int = 20
    checkpoint_every: int = 1
    grad_clip: float | None = None
    progress: bool = True
    max_steps: int = 0  # > 0: the exact number of optimisation steps of the whole run (may end mid-epoch)

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "max_bad_steps", "checkpoint_every"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer; got {value!r}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0; got {self.learning_rate!r}")
        if not isinstance(self.max_steps, int) or self.max_steps < 0:
            raise ValueError(f"max_steps must be an integer >= 0; got {self.max_steps!r}")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ValueError(f"grad_clip must be > 0 or None; got {self.grad_clip!r}")


@dataclasses.dataclass
class TrainResult:
    model: Any
    history: list[dict]
    steps: int
    bad_steps: int
    wall_time_s: float
    run_dir: Path


def epoch_batches(data: SceneSample, batch_size: int, seed: int) -> Callable[[int], Iterator[SceneSample]]:
    """The default ``batches``: ``training.data.batching.SceneBatches`` with shuffling seeded by ``(seed, epoch)``
    and the partial last batch dropped (every step has the compiled shape)."""
    scene_batches = SceneBatches(data, batch_size, shuffle=True, seed=seed, drop_last=True)
    return lambda epoch: (batch.sample for batch in scene_batches.epoch(epoch))


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    adam = optax.adam(config.learning_rate)
    if config.grad_clip is None:
        return adam
    return optax.chain(optax.clip_by_global_norm(config.grad_clip), adam)


def _select(flag: jax.Array, new: Any, old: Any) -> Any:
    """``new`` where ``flag`` else ``old``, leaf by leaf over arrays (static parts are shared)."""
    new_arrays, static = eqx.partition(new, eqx.is_array)
    old_arrays, _ = eqx.partition(old, eqx.is_array)
    chosen = jax.tree.map(lambda a, b: jnp.where(flag, a, b), new_arrays, old_arrays)
    return eqx.combine(chosen, static)


def make_train_step(loss_fn: Callable, optimizer: optax.GradientTransformation) -> Callable:
    """One guarded Adam step: ``(model, opt_state, batch, key, step) -> (model, opt_state, loss, aux, finite)``."""

    @eqx.filter_jit
    def train_step(model, opt_state, batch, key, step):
        (loss, aux), grads = eqx.filter_value_and_grad(loss_fn, has_aux=True)(model, batch, key, step)
        grad_leaves = jax.tree.leaves(eqx.filter(grads, eqx.is_inexact_array))
        finite = jnp.isfinite(loss) & jnp.all(jnp.stack([jnp.all(jnp.isfinite(g)) for g in grad_leaves]))
        # Zero the gradient of a bad step so the discarded update cannot raise floating-point errors either.
        grads = jax.tree.map(lambda g: jnp.where(finite, g, 0.0) if eqx.is_inexact_array(g) else g, grads)
        updates, new_opt_state = optimizer.update(grads, opt_state, eqx.filter(model, eqx.is_inexact_array))
        new_model = eqx.apply_updates(model, updates)
        return _select(finite, new_model, model), _select(finite, new_opt_state, opt_state), loss, aux, finite

    return train_step


def _state_paths(run_dir: Path) -> tuple[Path, Path]:
    return run_dir / "checkpoints" / "state.eqx", run_dir / "checkpoints" / "state.json"


def _save_state(run_dir: Path, model, opt_state, info: dict) -> None:
    leaves_path, info_path = _state_paths(run_dir)
    buffer = io.BytesIO()
    eqx.tree_serialise_leaves(buffer, (model, opt_state))
    atomic_write_bytes(leaves_path, buffer.getvalue())
    write_json(info_path, {"format": STATE_FORMAT, "format_version": STATE_FORMAT_VERSION, **info})


def _load_state(run_dir: Path, model, opt_state, config: TrainConfig):
    leaves_path, info_path = _state_paths(run_dir)
    if not (leaves_path.exists() and info_path.exists()):
        raise FileNotFoundError(f"nothing to resume in {run_dir}: no checkpoints/state.eqx + state.json")
    what = "resp training state"
    check_readable(leaves_path, what)
    info = check_header(info_path, read_json(info_path), STATE_FORMAT, STATE_FORMAT_VERSION, what)
    try:
        model, opt_state = eqx.tree_deserialise_leaves(leaves_path, (model, opt_state))
    except Exception as err:  # equinox raises assorted errors for truncated or mismatched files
        first = (str(err).strip().splitlines() or [type(err).__name__])[0][:200]
        raise FileFormatError(f"{leaves_path}: truncated or not this run's model/optimiser ({first})") from None
    return model, opt_state, info


def _differences(old: dict, new: dict, skip: tuple = ()) -> list[str]:
    """``key (old -> new)`` for every leaf whose value differs, nested keys joined by dots (values shortened)."""
    def short(value):
        text = json.dumps(value, sort_keys=True, default=str)
        return text if len(text) <= 40 else text[:37] + "..."

    out = []
    for k in sorted((set(old) | set(new)) - set(skip)):
        a, b = old.get(k), new.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += [f"{k}.{d}" for d in _differences(a, b)]
        elif a != b:
            out.append(f"{k} ({short(a)} -> {short(b)})")
    return out


def check_resumable(run_dir: Path, record: dict) -> None:
    """Refuse to resume ``run_dir`` with other data or settings than it was started with: ``record`` (the
    ``config.json`` this call would write) must equal the saved one except in the run lengths."""
    if not (run_dir / "config.json").is_file():
        raise FileNotFoundError(f"nothing to resume in {run_dir}: no config.json")
    saved = read_json(run_dir / "config.json")
    if not isinstance(saved, dict):
        raise FileFormatError(f"{run_dir / 'config.json'}: not a resp run config")
    train_diff = _differences(saved.get("train") or {}, record["train"], LENGTH_FIELDS)
    other_diff = _differences({k: v for k, v in saved.items() if k != "train"}, {k: v for k, v in record.items() if k != "train"})
    differ = other_diff + [f"train.{d}" for d in train_diff]
    if differ:
        raise ValueError(f"cannot resume {run_dir}: it was started with other settings: {'; '.join(differ)}")


def train(
    model: Any,
    loss_fn: Callable,
    data: SceneSample,
    config: TrainConfig,
    run_dir: str | Path,
    *,
    batches: Callable[[int], Iterable[SceneSample]] | None = None,
    run_info: dict | None = None,
    resume: bool = False,
    on_epoch_end: Callable[[int, Any], dict] | None = None,
) -> TrainResult:
    """Train ``model`` on ``data`` with ``loss_fn``; see the module docstring for the protocol.

    ``run_info`` (JSON-able) is stored in ``config.json`` next to the training config and the model config.
    ``on_epoch_end(epoch, model) -> dict`` may add validation numbers to that epoch's metrics row.
    ``resume=True`` continues from ``run_dir/checkpoints`` (the training config must match, ``epochs`` may grow).
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    n = num_scenes(data)
    if n < config.batch_size:
        raise ValueError(f"{n} training examples are fewer than one batch of {config.batch_size}")
    steps_per_epoch = n // config.batch_size
    if batches is None:
        batches = epoch_batches(data, config.batch_size, config.seed)
    # Weakly typed leaves (arrays built from Python scalars) would come back strongly typed after one step and
    # make the jitted step compile twice.
    model = jax.tree.map(lambda x: jnp.array(x, dtype=x.dtype) if eqx.is_array(x) else x, model)
    optimizer = make_optimizer(config)
    opt_state = optimizer.init(eqx.filter(model, eqx.is_inexact_array))
    history: list[dict] = []
    start_epoch, step, bad_steps, elapsed_before = 0, 0, 0, 0.0
    model_config = model.config.to_dict() if hasattr(getattr(model, "config", None), "to_dict") else None
    record = json.loads(json.dumps(
        {"train": dataclasses.asdict(config), "model_kind": getattr(type(model), "KIND", type(model).__name__),
         "model": model_config, "n_train": n, **(run_info or {})},
        default=str,
    ))
    if resume:
        check_resumable(run_dir, record)
        model, opt_state, info = _load_state(run_dir, model, opt_state, config)
        history, start_epoch = info["history"], info["epochs_done"]
        step, bad_steps, elapsed_before = info["step"], info["bad_steps"], info.get("wall_time_s", 0.0)
    else:  # a fresh run (into a new or --overwrite folder): an older run's state must never be resumed with it
        for stale in _state_paths(run_dir):
            stale.unlink(missing_ok=True)
    # Commit the optimiser state to the model's placement: an uncommitted leaf (Adam's step count) comes back
    # committed from the first step, which would make the jitted step compile a second time.
    model_leaves = jax.tree.leaves(eqx.filter(model, eqx.is_array))
    if model_leaves:
        opt_state = jax.device_put(opt_state, model_leaves[0].sharding)
    write_json(run_dir / "config.json", record)
    train_step = make_train_step(loss_fn, optimizer)
    root = jax.random.PRNGKey(config.seed)
    step_root = jax.random.fold_in(root, 1)
    started = time.perf_counter()
    total_steps = config.epochs * steps_per_epoch
    if config.max_steps:
        total_steps = min(total_steps, config.max_steps)
    saved = f"nothing yet (no epoch finished); {run_dir / 'config.json'} records the settings"
    if resume:
        saved = f"the checkpoint of epoch {start_epoch} (step {step}) is unchanged in {run_dir / 'checkpoints'}"
    try:
        with contextlib.ExitStack() as stack:
            bar = None  # made after the first step: that step compiles, and its time must not set the rate or ETA
            for epoch in range(start_epoch, config.epochs):
                if step >= total_steps:
                    break
                sums: dict[str, float] = {}
                good = 0
                for batch in batches(epoch):
                    if step >= total_steps:
                        break
                    key = jax.random.fold_in(step_root, step)
                    with phase("compile the training step", config.progress) if bar is None else contextlib.nullcontext():
                        model, opt_state, loss, aux, finite = train_step(model, opt_state, batch, key, jnp.int32(step))
                    step += 1
                    if bar is None:
                        bar = stack.enter_context(tqdm(total=total_steps, initial=step, desc="train", unit="step",
                                                       disable=not config.progress))
                    else:
                        bar.update(1)
                    if not bool(finite):
                        bad_steps += 1
                        bar.set_postfix(bad=bad_steps)
                        if bad_steps > config.max_bad_steps:
                            raise TrainingDiverged(
                                f"{bad_steps} steps with non-finite loss/gradient (limit {config.max_bad_steps}); "
                                f"last good checkpoint in {run_dir / 'checkpoints'}"
                            )
                        continue
                    good += 1
                    terms = {"loss": float(loss), **{k: float(v) for k, v in aux.items()}}
                    for k, v in terms.items():
                        sums[k] = sums.get(k, 0.0) + v
                    if good % 10 == 1:
                        bar.set_postfix({k: f"{v / good:.3g}" for k, v in sums.items()} | {"ep": epoch + 1})
                row = {"epoch": epoch + 1, "step": step, "bad_steps": bad_steps,
                       "time_s": elapsed_before + time.perf_counter() - started}
                row.update({k: v / max(good, 1) for k, v in sums.items()})
                if on_epoch_end is not None:
                    row.update(on_epoch_end(epoch + 1, model))
                history.append(row)
                write_jsonl(run_dir / "metrics.jsonl", history)
                if (epoch + 1) % config.checkpoint_every == 0 or epoch + 1 == config.epochs or step >= total_steps:
                    _save_state(run_dir, model, opt_state, {
                        "epochs_done": epoch + 1, "step": step, "bad_steps": bad_steps, "history": history,
                        "train_config": dataclasses.asdict(config), "wall_time_s": row["time_s"],
                    })
                    saved = f"the checkpoint of epoch {epoch + 1} (step {step}) in {run_dir / 'checkpoints'}"
    except KeyboardInterrupt:
        raise KeyboardInterrupt(f"training interrupted at step {step}; saved: {saved}; continue with --resume") from None
    wall = elapsed_before + time.perf_counter() - started
    if hasattr(type(model), "KIND"):
        save_model(run_dir / "model", model, {"steps": step, "epochs": config.epochs, "seed": config.seed})
    if history:
        plot_loss_curves(history, run_dir / "loss.png")
    return TrainResult(model=model, history=history, steps=step, bad_steps=bad_steps, wall_time_s=wall, run_dir=run_dir)


def describe(result: TrainResult) -> str:
    last = result.history[-1] if result.history else {}
    return json.dumps({"steps": result.steps, "bad_steps": result.bad_steps, "wall_time_s": round(result.wall_time_s, 1),
                       **{k: round(v, 4) for k, v in last.items() if isinstance(v, float)}})
