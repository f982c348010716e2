"""What both PPO examples report: return summaries and the learning-curve figure with the evaluation lines."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

EVAL_COLOURS = {"trained": "C0", "scripted": "C1", "best_constant": "C2", "random": "C3"}


def summary(returns: np.ndarray) -> dict:
    """``{"mean", "sem"}`` of episode returns ``(B,)``."""
    return {"mean": float(np.mean(returns)), "sem": float(np.std(returns, ddof=1) / np.sqrt(len(returns)))}


def save_learning_curve(path: Path, draw, results: dict, title: str) -> None:
    """The learning curve PNG (written atomically): ``draw(ax)`` plots the training points, then one dashed line
    per evaluated policy of ``results`` (those of ``EVAL_COLOURS`` it holds)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from resp_env.atomic import atomic_write_bytes

    fig = Figure(figsize=(6, 3.5), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(111)
    draw(ax)
    for key, colour in EVAL_COLOURS.items():
        if key not in results:
            continue
        label = key if key != "best_constant" else f"best constant (a = {results[key]['action']:g})"
        ax.axhline(results[key]["mean"], color=colour, ls="--", lw=1, label=f"eval: {label}")
    ax.set_xlabel("env steps")
    ax.set_ylabel("episode return")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    atomic_write_bytes(path, buffer.getvalue())
