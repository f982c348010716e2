"""Model checkpoints a policy can load without the training stack: Equinox leaves plus a JSON config.

``save_model(path, model)`` writes ``<path>.eqx`` (``eqx.tree_serialise_leaves``) and ``<path>.json``
(``{"format", "format_version", "kind", "config", "metadata"}``), both atomically. ``load_model(path)`` rebuilds
the skeleton from the JSON and reads the leaves. A model class takes part by having ``KIND`` (a string),
``config.to_dict()`` and a classmethod ``from_config(values: dict, key) -> model`` (``agents.model``'s
``ResponsibilityModel``), and by being listed in ``MODEL_KINDS``, the one table of checkpoint kinds
(``"kind": "module:Class"``, imported on load, so a fresh process can load every kind).
"""

from __future__ import annotations

import importlib
import json
import os
from pathlib import Path
from typing import Any

import equinox as eqx
import jax

from resp_env.atomic import atomic_open
from resp_env.file_format import FileFormatError, check_header, check_readable
from resp_env.free_flow import PROFILE_FILE

FORMAT_NAME = "resp-model"
# Version 2: the filter settings are one nested ``filter`` entry and training settings are not in the config.
FORMAT_VERSION = 2
MODEL_KINDS: dict[str, str] = {
    "mlp_cvae": "agents.mlp_cvae:MLPCVAE",
    "transformer_cvae": "agents.transformer_cvae:TransformerCVAE",  # also the direct-u baseline (config.direct_u)
    "desired_mlp": "agents.desired_model:DesiredModel",  # the learned desired policy (not a responsibility model)
}


def checkpoint_paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(leaves.eqx, config.json)`` for a checkpoint stem, or for either of its two files."""
    path = Path(path)
    if path.suffix in (".eqx", ".json"):
        path = path.with_suffix("")
    return path.with_name(path.name + ".eqx"), path.with_name(path.name + ".json")


def _atomic_write(path: Path, write) -> None:
    with atomic_open(path, "wb") as handle:
        write(handle)


def save_model(path: str | os.PathLike, model: Any, metadata: dict | None = None) -> Path:
    """Write ``model`` as a checkpoint stem ``path``; returns the stem."""
    leaves_path, config_path = checkpoint_paths(path)
    header = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "kind": type(model).KIND,
        "config": model.config.to_dict(),
        "metadata": metadata or {},
    }
    _atomic_write(leaves_path, lambda f: eqx.tree_serialise_leaves(f, model))
    _atomic_write(config_path, lambda f: f.write(json.dumps(header, indent=2).encode()))
    return leaves_path.with_suffix("")


def read_header(path: str | os.PathLike) -> dict:
    """The JSON half of a checkpoint, validated."""
    _, config_path = checkpoint_paths(path)
    what = "resp model config"
    check_readable(config_path, what)
    try:
        header = json.loads(config_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FileFormatError(f"{config_path}: not a {what} ({_first_line(err)})") from None
    check_header(config_path, header, FORMAT_NAME, FORMAT_VERSION, what, "retrain the model with this resp")
    if not isinstance(header.get("config"), dict):
        raise ValueError(f"{config_path} has no model config")
    if header.get("kind") not in MODEL_KINDS:
        raise ValueError(f"{config_path}: unknown model kind {header.get('kind')!r}; known: {sorted(MODEL_KINDS)}")
    return header


def model_class(kind: str) -> type:
    module_name, _, class_name = MODEL_KINDS[kind].partition(":")
    return getattr(importlib.import_module(module_name), class_name)


def load_model(path: str | os.PathLike) -> Any:
    """Rebuild the model saved at checkpoint stem ``path`` (or either of its files). A malformed checkpoint raises
    ``ValueError`` with one line naming the file and what is wrong."""
    header = read_header(path)
    leaves_path, config_path = checkpoint_paths(path)
    check_readable(leaves_path, "resp model checkpoint (.eqx)")
    config = _with_run_profile(header["config"], config_path.parent / PROFILE_FILE)
    try:
        skeleton = model_class(header["kind"]).from_config(config, jax.random.PRNGKey(0))
    except (TypeError, ValueError) as err:
        raise ValueError(f"{config_path}: invalid {header['kind']} config: {_first_line(err)}") from None
    try:
        return eqx.tree_deserialise_leaves(leaves_path, skeleton)
    except Exception as err:  # equinox raises assorted errors for truncated or mismatched files
        raise ValueError(
            f"{leaves_path} is truncated or does not match the {header['kind']} model of {config_path.name} "
            f"({type(err).__name__}: {_first_line(err)})"
        ) from None


def _with_run_profile(config: dict, profile_path: Path) -> dict:
    """A ``free_flow`` model's config from before models stored their road (``desired_profile``): the profile its
    run folder kept beside it (``RUN/free_flow.json``), so the model still acts with the road it was trained on."""
    if config.get("desired") != "free_flow" or config.get("desired_profile") is not None or not profile_path.is_file():
        return config
    return dict(config, desired_profile=json.loads(profile_path.read_text()))


def load_run_model(run: str | os.PathLike, expected: type | None = None, command: str = "a resp training") -> Any:
    """The final model of a training run folder (``RUN/model.eqx`` + ``model.json``), or of a checkpoint stem;
    with ``expected``, it must be an instance of that class (``command`` names the run kind in the error)."""
    run = Path(run)
    stem = run / "model" if run.is_dir() else run
    if run.is_dir() and not (run / "model.json").exists():
        raise FileNotFoundError(f"{run / 'model.json'} not found: is {run} a finished {command} run?")
    model = load_model(stem)
    if expected is not None and not isinstance(model, expected):
        raise ValueError(f"{checkpoint_paths(stem)[1]} holds a {type(model).__name__}, not a {expected.__name__}")
    return model


def _first_line(err: Exception) -> str:
    text = str(err).strip().splitlines()
    return text[0][:200] if text else type(err).__name__
