"""A run folder: config, metrics and plots of one training/evaluation run, every file written atomically.

Layout (``training.train`` and the CLI fill it): ``config.json`` (everything needed to rerun, seeds included),
``metrics.jsonl`` (one JSON object per epoch), ``loss.png``, ``checkpoints/`` (resumable training state),
``model.eqx`` + ``model.json`` (the final model, ``agents.checkpoint``), and evaluation outputs (``metrics.json``,
figures, ``report.md``).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Iterable

from resp_env.atomic import atomic_path, atomic_write_bytes


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        value = value.item()
    elif hasattr(value, "tolist"):
        return _jsonable(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None  # JSON has no NaN/inf
    return value


def write_json(path: str | os.PathLike, value: Any) -> Path:
    """Atomic, indented JSON (numpy/JAX scalars and arrays converted; non-finite floats become null)."""
    return atomic_write_bytes(path, (json.dumps(_jsonable(value), indent=2) + "\n").encode())


def write_jsonl(path: str | os.PathLike, rows: Iterable[dict]) -> Path:
    """Atomic JSON-lines file, one object per row."""
    text = "".join(json.dumps(_jsonable(row)) + "\n" for row in rows)
    return atomic_write_bytes(path, text.encode())


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist")
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({' '.join(str(err).split())[:200]})") from None


def file_sha256(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes (identifies the data a run was trained on)."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def new_figure(nrows: int = 1, ncols: int = 1, figsize: tuple[float, float] = (6.0, 4.0), layout: str | None = None,
               **subplots: Any):
    """``(figure, axes)`` like ``plt.subplots`` but without pyplot: no global figure registry and no backend is
    chosen or changed (importing resp never touches matplotlib's interactive state). Save with ``save_figure``."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout=layout)
    return fig, fig.subplots(nrows, ncols, **subplots)


def plot_loss_curves(history: list[dict], path: str | os.PathLike, keys: Iterable[str] = ("loss", "nll", "kl")) -> Path:
    """One panel per loss term against the epoch (PNG). A term that stays positive is drawn on a log scale, so
    the first epoch's large value does not flatten the rest of the curve (the NLL can be negative: linear)."""
    keys = [k for k in keys if any(k in row for row in history)]
    fig, axes = new_figure(1, max(len(keys), 1), figsize=(4 * max(len(keys), 1), 3), squeeze=False)
    labels = {"loss": "loss (nats per scene)", "nll": "NLL (nats per scene)", "kl": "KL (nats per scene)"}
    for ax, key in zip(axes[0], keys):
        epochs = [row["epoch"] for row in history if row.get(key) is not None]
        values = [row[key] for row in history if row.get(key) is not None]
        ax.plot(epochs, values, marker="o", ms=3)
        if values and min(values) > 0:
            ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_ylabel(labels.get(key, key))
        ax.set_title(key)
        ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return save_figure(fig, path)


def save_figure(fig, path: str | os.PathLike, dpi: int = 110) -> Path:
    """Save a matplotlib figure atomically as PNG (and close it if pyplot made it)."""
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=dpi)
    finally:
        import sys

        if "matplotlib.pyplot" in sys.modules:
            sys.modules["matplotlib.pyplot"].close(fig)
    return Path(path)
