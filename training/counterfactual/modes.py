"""What a counterfactual changes: gamma modes defined relative to the scene, ``--gamma`` values, ``--swap``.

The filter's objective, per agent, is ``gamma_i |u_i - udes_i|^2 + beta1 |u_i|^2`` (the paper's Problem 2) =
``w_i |u_i - u0_i|^2 + const`` with the *weight* ``w_i = gamma_i + beta1`` and the unconstrained optimum
``u0_i = gamma_i / w_i udes_i``. The filter divides every weight by the largest one (``resp_env.filter``), so
only the ratios ``w_i / w_j`` decide how a binding row's correction is shared (agent i takes a share
proportional to ``1 / w_i``). With the constraint-only objective (``FilterParams.objective``; ``beta1 <=
resp_env.filter.CONSTRAINT_ONLY_BETA1``: ``u0_i = udes_i``, gamma acts only through binding rows) the weight is
gamma itself. The along-track objective has the paper's weights and floor; only its ``u0_i`` keeps the part of
``udes_i`` across the velocity (``resp_env.filter.unconstrained_optimum``), so a yielding agent keeps to its lane.
``Objective`` names which of the three a filter uses.

Modes, applied at every step of a replay to the gammas the policy gives that step (so they hold whatever the
model's scale, and whatever the other agents' gammas do during the replay):

- ``selfish`` with factor ``F > 1`` (``--gamma xF``; default ``DEFAULT_FACTOR``): ``w_i = F max_j w_j`` over the
  other present agents j (those not themselves given a relative mode): the agent's gamma is above every other
  one's, and it takes at most ``1 / F`` of the share any other agent takes of a row between them.
- ``yielding`` with factor ``F > 1`` (``--gamma /F``): ``w_i = min_j w_j / F``, but never a gamma below
  ``Objective.desired_floor`` (0 with the paper's objective: below it ``u0_i`` points against the desired
  control; the convexity floor ``-beta1 + margin`` with the constraint-only one). The agent's gamma is below
  every other one's whenever the smallest other gamma is above that floor (``mode_holds`` reports when not).
- an absolute ``--gamma VALUE``: the agent's gamma is VALUE at every step (refused below the desired floor for
  ``yielding``).
- ``--swap A B``: agents A and B exchange the gammas the policy gives them, at every step of the replay.

Everything is arrays (``GammaChange``: per slot a source slot, a mode code and a value), so every change of a
scene runs through ONE compiled replay (``training.counterfactual.replay``): a new mode, agent or factor does not
recompile.
"""

from __future__ import annotations

import abc
import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

KEEP, ABSOLUTE, ABOVE, BELOW = 0, 1, 2, 3  # mode codes of GammaChange.mode
DEFAULT_FACTOR = 10.0
MAX_FACTOR = 1000.0  # relative factors are limited so that the replay's gamma range can hold them
MODES = ("selfish", "yielding", "posterior")


# -- the objective ---------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Objective:
    """The filter objective a replay uses, in the terms the modes are defined in (module docstring)."""

    name: str  # FilterParams.objective: "paper", "along_track" (beta1 > 0) or "constraint_only" (beta1 ~ 0)
    beta1: float
    desired_floor: float  # the smallest gamma a yielding agent gets

    def describe(self) -> str:
        if self.name == "paper":
            return (f"paper: gamma |u - u_des|^2 + beta1 |u|^2 with beta1 = {self.beta1:g}; weight w = gamma + beta1; "
                    f"gamma < 0 drives against u_des, so yielding stays at gamma >= {self.desired_floor:g}")
        if self.name == "along_track":
            return (f"along_track: gamma |u - u_des|^2 + beta1 |u - u_des_lateral|^2 with beta1 = {self.beta1:g}: "
                    "gamma scales only the part of u_des along the velocity; weight w = gamma + beta1; gamma < 0 "
                    f"drives against u_des, so yielding stays at gamma >= {self.desired_floor:g}")
        return ("constraint_only: gamma |u - u_des|^2 (beta1 = 0): u = u_des wherever no row binds; weight w = gamma; "
                f"yielding stays at gamma >= {self.desired_floor:g} (convexity)")

    def to_json(self) -> dict:
        return {"name": self.name, "beta1": self.beta1, "desired_floor": self.desired_floor,
                "description": self.describe()}


def objective_of(filter_params) -> Objective:
    """The ``Objective`` of ``resp_env.filter.FilterParams``: its ``objective`` field, with its numbers."""
    return Objective(name=filter_params.objective, beta1=float(filter_params.beta1),
                     desired_floor=max(0.0, float(filter_params.gamma_floor)))


# -- --gamma values --------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class GammaSetting:
    """A parsed ``--gamma``: ``kind`` ``"absolute"`` (``value`` is the gamma), ``"times"`` (``xF``: F times the
    scene reference) or ``"divide"`` (``/F``)."""

    kind: str
    value: float

    def __str__(self) -> str:
        return {"absolute": f"{self.value:g}", "times": f"x{self.value:g}", "divide": f"/{self.value:g}"}[self.kind]


def parse_gamma(text: str) -> GammaSetting:
    """``"xF"``, ``"/F"`` (relative, ``1 < F <= MAX_FACTOR``) or a finite number; ``ValueError`` (one line) else."""
    raw = str(text).strip()
    kind = "times" if raw[:1] in ("x", "X", "*") else "divide" if raw[:1] == "/" else "absolute"
    number = raw[1:] if kind != "absolute" else raw
    try:
        value = float(number)
    except ValueError:
        raise ValueError(f"--gamma {text!r}: expected a number (absolute gamma), xF or /F (F > 1 times / divided by "
                         "the scene's other gammas)") from None
    if not math.isfinite(value):
        raise ValueError(f"--gamma {text!r}: must be finite")
    if kind != "absolute" and not 1.0 < value <= MAX_FACTOR:
        raise ValueError(f"--gamma {text!r}: the factor must be in (1, {MAX_FACTOR:g}]")
    return GammaSetting(kind, value)


def mode_setting(mode: str, setting: GammaSetting | None, objective: Objective) -> tuple[int, float]:
    """``(mode code, value)`` of ``selfish``/``yielding`` with an optional ``--gamma`` (module docstring)."""
    if mode not in ("selfish", "yielding"):
        raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    if setting is None:
        return (ABOVE if mode == "selfish" else BELOW), DEFAULT_FACTOR
    if setting.kind == "absolute":
        if mode == "yielding" and setting.value < objective.desired_floor:
            raise ValueError(f"--gamma {setting}: a yielding gamma below {objective.desired_floor:g} drives against "
                             f"the desired control ({objective.name} objective); use /F for 'below every other'")
        return ABSOLUTE, setting.value
    if mode == "selfish" and setting.kind != "times":
        raise ValueError(f"--gamma {setting}: selfish puts the agent above every other: use xF (F > 1)")
    if mode == "yielding" and setting.kind != "divide":
        raise ValueError(f"--gamma {setting}: yielding puts the agent below every other: use /F (F > 1)")
    return (ABOVE if mode == "selfish" else BELOW), setting.value


# -- changes ---------------------------------------------------------------------------------------------------
class GammaChange(eqx.Module):
    """One world's change of gamma, per slot (leading axes allowed for several worlds):

    - ``source (N,)``: slot whose policy gamma the slot takes (itself, or its partner of a swap);
    - ``mode (N,)``: ``KEEP``, ``ABSOLUTE``, ``ABOVE`` (selfish) or ``BELOW`` (yielding);
    - ``value (N,)``: the absolute gamma (``ABSOLUTE``) or the factor F (``ABOVE``/``BELOW``).
    """

    source: Int[Array, "N"]
    mode: Int[Array, "N"]
    value: Float[Array, "N"]

    @staticmethod
    def identity(n: int) -> "GammaChange":
        return GammaChange(np.arange(n, dtype=np.int32), np.zeros(n, np.int32), np.ones(n, np.float32))

    def with_swap(self, a: int, b: int) -> "GammaChange":
        source = np.array(self.source)
        source[a], source[b] = source[b], source[a]
        return dataclasses.replace(self, source=source)

    def with_mode(self, slots, code: int, value: float) -> "GammaChange":
        mode, values = np.array(self.mode), np.array(self.value, np.float32)
        mode[list(slots)] = code
        values[list(slots)] = value
        return dataclasses.replace(self, mode=mode, value=values)

    @property
    def altered(self) -> np.ndarray:
        """Slots whose gamma this change touches ``(N,)``."""
        return (np.asarray(self.mode) != KEEP) | (np.asarray(self.source) != np.arange(np.asarray(self.source).shape[-1]))


def stack_changes(changes: list[GammaChange]) -> GammaChange:
    return jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *changes)


def apply_change(gamma: Float[Array, "N"], present: Bool[Array, "N"], change: GammaChange,
                 objective: Objective) -> Float[Array, "N"]:
    """The changed gammas of one step (module docstring); slots not present keep ``gamma``."""
    n = gamma.shape[0]
    swapped = gamma[change.source]
    weight = swapped + objective.beta1
    relative = (change.mode == ABOVE) | (change.mode == BELOW)
    reference = present & ~relative  # whom a relative mode compares with
    others = reference[None, :] & ~jnp.eye(n, dtype=bool)  # (i, j): j is another reference agent of i
    w_max = jnp.max(jnp.where(others, weight[None, :], -jnp.inf), axis=1)
    w_min = jnp.min(jnp.where(others, weight[None, :], jnp.inf), axis=1)
    has_other = others.any(axis=1)
    above = change.value * w_max - objective.beta1
    below = jnp.maximum(w_min / change.value - objective.beta1, objective.desired_floor)
    out = jnp.where(change.mode == ABSOLUTE, change.value.astype(gamma.dtype), swapped)
    out = jnp.where((change.mode == ABOVE) & has_other, above.astype(gamma.dtype), out)
    out = jnp.where((change.mode == BELOW) & has_other, below.astype(gamma.dtype), out)
    return jnp.where(present, out, gamma)


class GammaMapPolicy(eqx.Module):
    """A responsibility policy whose gammas are ``base``'s mapped by ``transform`` every step (subclasses say how).
    The base policy runs for every agent with the same keys, so an identity map reproduces it exactly."""

    base: object

    @property
    def action_mode(self) -> str:
        return "responsibility"

    @abc.abstractmethod
    def transform(self, gamma, state):
        """The gammas ``(N,)`` to act with, from ``base``'s ``gamma (N,)`` in ``state``."""

    def init(self, state, params, recorded=None):
        return self.base.init(state, params, recorded)

    def __call__(self, key, state, carry, params):
        gamma, carry = self.base(key, state, carry, params)
        return self.transform(gamma, state), carry


class ChangedGammaPolicy(GammaMapPolicy):
    """``base`` (a responsibility policy) with its gammas changed every step by ``change``."""

    change: GammaChange
    objective: Objective = eqx.field(static=True)

    def transform(self, gamma, state):
        return apply_change(gamma, state.present, self.change, self.objective)


def mode_holds(gamma: np.ndarray, present: np.ndarray, slot: int, mode: str, reference: np.ndarray) -> float | None:
    """Share of steps at which slot's gamma is above (selfish) / below (yielding) every other ``reference``
    present agent's, over ``gamma (T, N)``, ``present (T, N)``; None when it never meets another agent."""
    g = np.asarray(gamma, np.float64)
    others = np.asarray(present, bool) & np.asarray(reference, bool)[None, :]
    others[:, slot] = False
    steps = np.asarray(present, bool)[:, slot] & others.any(1)
    if not steps.any():
        return None
    if mode == "selfish":
        ok = g[:, slot] > np.where(others, g, -np.inf).max(1)
    else:
        ok = g[:, slot] < np.where(others, g, np.inf).min(1)
    return float(ok[steps].mean())


__all__ = ["ABOVE", "ABSOLUTE", "BELOW", "KEEP", "DEFAULT_FACTOR", "MAX_FACTOR", "MODES", "ChangedGammaPolicy",
           "GammaChange", "GammaSetting", "Objective", "apply_change", "mode_holds", "mode_setting", "objective_of",
           "parse_gamma", "stack_changes"]
