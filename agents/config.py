"""Model configurations as JSON-able dictionaries (checkpoints store them beside the weights).

``FilterConfig`` is the one spelling of the responsibility filter's settings inside a model config (every model
embeds it as ``config.filter``); ``FilterConfig.params()`` gives the ``resp_env.filter.FilterParams`` it stands for.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from resp_env.cbf import CBF_KINDS, CBFParams
from resp_env.filter import SOLVERS, FilterParams

ConfigT = TypeVar("ConfigT", bound="DictConfig")


class DictConfig:
    """Mixin for frozen dataclass configs: ``to_dict`` and a ``from_dict`` that names unknown options.

    A field whose type is itself a ``DictConfig`` dataclass (e.g. ``filter: FilterConfig``) is written as a nested
    dictionary and rebuilt from one.
    """

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)  # type: ignore[call-overload]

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
            if isinstance(value, dict) and isinstance(default, DictConfig):
                value = type(default).from_dict(value)
            built[name] = value
        return cls(**built)


def _default(field: dataclasses.Field) -> Any:
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None


_DEFAULT = FilterParams()


@dataclasses.dataclass(frozen=True)
class FilterConfig(DictConfig):
    """The responsibility filter a model was trained with (Problem 2; see ``resp_env.filter.FilterParams``).

    ``beta1``/``beta2``: the QP weights (gamma's convexity floor is ``-beta1 + gamma_margin``); ``u_max``: control
    box (m/s^2); ``solver``/``iterations``: the solver and its interior-point iteration count (``None``: the
    solver's default); ``cbf_a1``/``cbf_a2`` (1/s) and ``cbf_margin`` (m): the pairwise CBF's gains and radius margin.
    """

    beta1: float = _DEFAULT.beta1
    beta2: float = _DEFAULT.beta2
    gamma_margin: float = _DEFAULT.gamma_margin
    u_max: float = _DEFAULT.u_max
    solver: str = _DEFAULT.solver
    iterations: int | None = _DEFAULT.iterations
    cbf_a1: float = _DEFAULT.cbf.a1
    cbf_a2: float = _DEFAULT.cbf.a2
    cbf_margin: float = _DEFAULT.cbf.margin
    cbf_kind: str = _DEFAULT.cbf.kind
    cbf_alpha: float = _DEFAULT.cbf.alpha
    cbf_horizon_s: float = _DEFAULT.cbf.horizon_s

    def __post_init__(self) -> None:
        if self.cbf_kind not in CBF_KINDS:
            raise ValueError(f"cbf_kind must be one of {', '.join(CBF_KINDS)}; got {self.cbf_kind!r}")
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}; got {self.solver!r}")
        for name in ("beta1", "beta2", "u_max", "cbf_a1", "cbf_a2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0):
                raise ValueError(f"filter {name} must be a positive number; got {value!r}")
        if self.iterations is not None and (not isinstance(self.iterations, int) or self.iterations < 1):
            raise ValueError(f"filter iterations must be a positive integer or None; got {self.iterations!r}")

    def params(self) -> FilterParams:
        """The ``FilterParams`` these settings describe."""
        return FilterParams(
            beta1=self.beta1,
            beta2=self.beta2,
            gamma_margin=self.gamma_margin,
            u_max=self.u_max,
            solver=self.solver,
            iterations=self.iterations,
            cbf=CBFParams(a1=self.cbf_a1, a2=self.cbf_a2, margin=self.cbf_margin, kind=self.cbf_kind,
                          alpha=self.cbf_alpha, horizon_s=self.cbf_horizon_s),
        )

    @classmethod
    def from_params(cls, params: FilterParams) -> "FilterConfig":
        """The settings of ``params`` (its CBF's ``min_distance``/``inert_h`` and ``tol`` keep their defaults)."""
        return cls(
            beta1=params.beta1, beta2=params.beta2, gamma_margin=params.gamma_margin, u_max=params.u_max,
            solver=params.solver, iterations=params.iterations,
            cbf_a1=params.cbf.a1, cbf_a2=params.cbf.a2, cbf_margin=params.cbf.margin, cbf_kind=params.cbf.kind,
            cbf_alpha=params.cbf.alpha, cbf_horizon_s=params.cbf.horizon_s,
        )
