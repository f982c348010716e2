"""Model configurations as JSON-able dictionaries (checkpoints store them beside the weights).

Every model config embeds the responsibility filter it was trained with as ``config.filter``, a
``resp_env.filter.FilterParams`` itself (the one spelling of the filter spec): it is written with
``FilterParams.to_dict`` (every field, the CBF nested) and read back with ``filter_from_dict``, which also
migrates the flattened layout of checkpoints written before (``cbf_a1``, ``cbf_kind``, ... beside ``beta1``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from resp_env.filter import SOLVERS, FilterParams

ConfigT = TypeVar("ConfigT", bound="DictConfig")

# The flattened fields of the old ``FilterConfig`` (checkpoint format 2 before the filter spec was embedded whole):
# ``cbf_<name>`` is ``CBFParams.<name>``; the other fields were FilterParams fields of the same name.
_LEGACY_CBF_PREFIX = "cbf_"
_LEGACY_FIELDS = ("beta1", "beta2", "gamma_margin", "u_max", "solver", "iterations", "cbf_a1", "cbf_a2", "cbf_margin",
                  "cbf_kind", "cbf_alpha", "cbf_horizon_s")


def filter_from_dict(values: dict[str, Any]) -> FilterParams:
    """The ``FilterParams`` of a config's ``filter`` entry: ``FilterParams.to_dict`` output, or the old flattened
    layout (``cbf_*`` keys), which meant the same filter with every other field at its default. Checks the values
    (positive weights, known solver and CBF kind) and raises ``ValueError`` naming the bad one."""
    if not isinstance(values, dict):
        raise ValueError(f"a filter spec must be a dictionary; got {type(values).__name__}")
    if any(key.startswith(_LEGACY_CBF_PREFIX) for key in values):
        unknown = set(values) - set(_LEGACY_FIELDS)
        if unknown:
            raise ValueError(f"unknown filter option(s) {sorted(unknown)} in a flattened filter spec")
        cbf = {k[len(_LEGACY_CBF_PREFIX):]: v for k, v in values.items() if k.startswith(_LEGACY_CBF_PREFIX)}
        values = {k: v for k, v in values.items() if not k.startswith(_LEGACY_CBF_PREFIX)} | {"cbf": cbf}
    params = FilterParams.from_dict(values)
    _check_filter(params)
    return params


def _check_filter(params: FilterParams) -> None:
    if params.solver not in SOLVERS:
        raise ValueError(f"filter solver must be one of {', '.join(SOLVERS)}; got {params.solver!r}")
    for name, value in (("beta1", params.beta1), ("beta2", params.beta2), ("u_max", params.u_max),
                        ("cbf.a1", params.cbf.a1), ("cbf.a2", params.cbf.a2), ("cbf.alpha", params.cbf.alpha)):
        if not (isinstance(value, (int, float)) and value > 0):
            raise ValueError(f"filter {name} must be a positive number; got {value!r}")
    if params.iterations is not None and (not isinstance(params.iterations, int) or params.iterations < 1):
        raise ValueError(f"filter iterations must be a positive integer or None; got {params.iterations!r}")


class DictConfig:
    """Mixin for frozen dataclass configs: ``to_dict`` and a ``from_dict`` that names unknown options.

    A field whose value is itself a ``DictConfig`` dataclass or a ``FilterParams`` is written as a nested
    dictionary and rebuilt from one (the filter through ``filter_from_dict``). A field whose metadata names a
    ``"json"`` class (one with ``to_json`` / ``from_json``, e.g. ``resp_env.free_flow.FreeFlowProfile``) is written
    with ``to_json`` and read back with that class's ``from_json`` (``None`` stays ``None``).
    """

    def to_dict(self) -> dict[str, Any]:
        out = {}
        for field in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, field.name)
            if isinstance(value, (DictConfig, FilterParams)):
                value = value.to_dict()
            elif "json" in field.metadata and value is not None:
                value = value.to_json()
            out[field.name] = value
        return out

    @classmethod
    def from_dict(cls: type[ConfigT], values: dict[str, Any]) -> ConfigT:
        if not isinstance(values, dict):
            raise ValueError(f"a {cls.__name__} must be a dictionary; got {type(values).__name__}")
        fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        unknown = set(values) - set(fields)
        if unknown:
            raise ValueError(f"unknown {cls.__name__} option(s) {sorted(unknown)}; known: {sorted(fields)}")
        built = {}
        for name, value in values.items():
            default = _default(fields[name])
            if isinstance(value, dict) and "json" in fields[name].metadata:
                value = fields[name].metadata["json"].from_json(value)
            elif isinstance(value, dict) and isinstance(default, FilterParams):
                value = filter_from_dict(value)
            elif isinstance(value, dict) and isinstance(default, DictConfig):
                value = type(default).from_dict(value)
            built[name] = value
        return cls(**built)


def _default(field: dataclasses.Field) -> Any:
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None
