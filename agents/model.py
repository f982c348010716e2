"""``ResponsibilityModel``: the one interface every learned model of resp implements.

A model maps ONE scene (a ``resp_env.sample.SceneSample`` without batch axis; ``jax.vmap`` for batches) to
responsibility allocations and the controls the responsibility filter makes of them:

- ``sample(key, sample, n) -> Prediction``: ``n`` draws from the prior path, z ~ p(z | s) -> gamma -> filter ->
  ``u_hat`` (a direct-u model predicts ``u_hat`` itself and reports ``gamma = 0``);
- ``sample_gamma(key, sample, posterior=False) -> gamma (N,)``: one draw of gamma alone (no filter solve), from the
  prior, or from the posterior q(z | s, u) given the observed controls ``sample.u``;
- ``reconstruct(key, sample, free_nats=0.0) -> (u_hat (N, 2), gamma (N,), kl ())``: the training path (one
  reparameterised posterior draw) used by ``training.losses``; ``free_nats`` floors each KL term;
- ``sigma() -> (N, 2)`` or ``(1, 2)``: the likelihood std of ``p(u | s, z)``;
- ``filter_params``: the filter the model was trained with (its ``config.filter``, a ``FilterParams``, whole);
- ``desired``: the desired policy it was trained with (``resp_env.desired.DesiredPolicy``, from its config's
  ``desired``, ``desired_gain`` and, where it has one, ``desired_profile``): the u_des its filter projects;
- ``predicts_gamma`` (``False`` for direct-u), ``history_steps`` (steps of history it conditions on) and
  ``fixed_slots`` (the agent-slot count a model is built for, ``None`` if any count works).

Checkpoints (``agents.checkpoint``) need ``KIND``, ``config.to_dict()`` and ``from_config(values, key)``.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from agents.desired_model import desired_policy
from resp_env.desired import DesiredPolicy
from resp_env.filter import FilterParams
from resp_env.sample import SceneSample


def gaussian_kl(q_mean: Array, q_log_var: Array, p_mean: Array, p_log_var: Array) -> Array:
    """``KL(N(q) || N(p))`` of diagonal Gaussians in nats, summed over the last axis: ``(..., Z) -> (...)``."""
    return 0.5 * jnp.sum(
        p_log_var - q_log_var + (jnp.exp(q_log_var) + (q_mean - p_mean) ** 2) / jnp.exp(p_log_var) - 1.0, axis=-1
    )


class Prediction(eqx.Module):
    """Draws of one scene: ``gamma (K, N)`` (0 for direct-u), ``u_hat (K, N, 2)``, filter ``slack (K,)``."""

    gamma: Float[Array, "K N"]
    u_hat: Float[Array, "K N 2"]
    slack: Float[Array, "K"]


class ResponsibilityModel(eqx.Module):
    """Abstract base of the learned models (see the module docstring for the contract)."""

    KIND: ClassVar[str]
    config: eqx.AbstractVar[Any]

    @property
    def filter_params(self) -> FilterParams:
        return self.config.filter

    @property
    def desired(self) -> DesiredPolicy:
        config = self.config
        return desired_policy(config.desired, config.desired_gain, config.desired_profile)

    @property
    def predicts_gamma(self) -> bool:
        return True

    @property
    @abc.abstractmethod
    def history_steps(self) -> int:
        """Steps of history (``SceneSample.history``) the model conditions on."""

    @property
    def fixed_slots(self) -> int | None:
        return None

    @abc.abstractmethod
    def sample(self, key: jax.Array, sample: SceneSample, n: int) -> Prediction:
        """``n`` draws from the prior path (see the module docstring)."""

    @abc.abstractmethod
    def sample_gamma(self, key: jax.Array, sample: SceneSample, posterior: bool = False) -> Float[Array, "N"]:
        """One gamma draw without solving the filter (prior, or posterior given ``sample.u``)."""

    @abc.abstractmethod
    def reconstruct(self, key: jax.Array, sample: SceneSample, free_nats: float = 0.0) -> tuple[Array, Array, Array]:
        """Training path: ``(u_hat (N, 2), gamma (N,), kl ())``."""

    @abc.abstractmethod
    def sigma(self) -> Array:
        """Likelihood std of ``p(u | s, z)``."""

    @classmethod
    @abc.abstractmethod
    def from_config(cls, values: dict[str, Any], key: jax.Array) -> "ResponsibilityModel":
        """A fresh model from ``config.to_dict()`` output (the checkpoint protocol)."""
