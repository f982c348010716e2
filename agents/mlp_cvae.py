"""The MLP responsibility CVAE of the paper's synthetic experiment (Equinox; no training code here).

    posterior q(z | s, u)   prior p(z | s)   decoder g(z, s) -> raw (N,) -> activation -> gamma (N,)
    -> responsibility filter (Problem 2) -> u_hat (N, 2),    p(u | s, z) = N(u | u_hat, sigma^2 I)

``s`` is the scene at the conditioning time (``SceneSample.states``, ``u_des``, ``present``, in the ego frame) and
``u`` the observed controls. Two latents:

- ``continuous``: z ~ N(mu, diag(var)) of size ``latent_size``; p(gamma | s) is the pushforward of p(z | s) under g.
- ``discrete``: ``latent_size`` categorical variables of ``n_categories`` classes, relaxed with Gumbel-softmax
  while training (one-hot draws at sampling); the decoder gives each latent vector a Gaussian over raw gamma, so
  p(gamma | s) is a Gaussian mixture with ``n_categories ** latent_size`` components weighted by the prior.

All methods work on one scene (a ``SceneSample`` without batch axis); ``jax.vmap`` them for batches.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from agents.config import DictConfig
from agents.model import Prediction, ResponsibilityModel, gaussian_kl
from resp_env.activations import ACTIVATIONS, apply_activation
from resp_env.filter import FilterParams, FilterResult, responsibility_filter
from resp_env.free_flow import FreeFlowProfile
from resp_env.sample import SceneSample

LATENTS = ("continuous", "discrete")
SIGMA_MODES = ("fixed", "learned")
LOG_SIGMA_RANGE = (-9.0, 2.0)  # learned sigma is clipped to [1e-4, 7.4]: keeps the NLL finite


@dataclasses.dataclass(frozen=True)
class MLPCVAEConfig(DictConfig):
    """Architecture and filter settings of an ``MLPCVAE`` (JSON-serialisable; validated on construction).

    Defaults are the paper's: three hidden layers of width 16 with tanh, latent size 2 (2 x 2 categories for the
    discrete latent). ``gamma_activation`` is one of ``resp_env.activations.ACTIVATIONS``. ``sigma`` is the fixed
    likelihood standard deviation (m/s^2), or the initial one when ``sigma_mode == "learned"`` (one per agent slot
    and axis). The ``*_scale`` fields divide positions, velocities and accelerations before the MLPs. ``filter``:
    the responsibility filter (``FilterParams``), which must match the data's; ``desired`` / ``desired_gain``: the
    desired policy of the data (the corridor's constant acceleration).
    """

    n_agents: int = 2
    latent: str = "continuous"
    latent_size: int = 2
    n_categories: int = 2
    hidden_width: int = 16
    hidden_layers: int = 3
    gamma_activation: str = "softmax"
    sigma_mode: str = "fixed"
    sigma: float = 0.02
    gumbel_temperature: float = 0.5
    position_scale: float = 10.0
    velocity_scale: float = 2.0
    accel_scale: float = 1.0
    filter: FilterParams = dataclasses.field(default_factory=FilterParams)
    desired: str = "constant_acceleration"
    desired_gain: float = 0.5
    desired_profile: FreeFlowProfile | None = dataclasses.field(default=None, metadata={"json": FreeFlowProfile})

    def __post_init__(self) -> None:
        choices = {
            "latent": LATENTS,
            "gamma_activation": ACTIVATIONS,
            "sigma_mode": SIGMA_MODES,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}; got {getattr(self, name)!r}")
        for name in ("n_agents", "latent_size", "hidden_width", "hidden_layers"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer; got {value!r}")
        if self.latent == "discrete" and (not isinstance(self.n_categories, int) or self.n_categories < 2):
            raise ValueError(f"n_categories must be an integer >= 2 for a discrete latent; got {self.n_categories!r}")
        for name in ("sigma", "gumbel_temperature", "position_scale", "velocity_scale", "accel_scale"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0):
                raise ValueError(f"{name} must be a positive number; got {value!r}")

    @property
    def latent_dim(self) -> int:
        """Width of z as the decoder sees it (one-hot blocks concatenated for the discrete latent)."""
        return self.latent_size if self.latent == "continuous" else self.latent_size * self.n_categories

    @property
    def n_components(self) -> int:
        """Mixture components of p(gamma | s) for the discrete latent."""
        return self.n_categories**self.latent_size


class MLPCVAE(ResponsibilityModel):
    """Responsibility CVAE with MLP encoders and decoder; see the module docstring."""

    KIND: ClassVar[str] = "mlp_cvae"
    # The MLP sees only the current state; two steps give ``observe_scene`` a velocity history in closed loop.
    HISTORY_STEPS: ClassVar[int] = 2

    posterior: eqx.nn.MLP
    prior: eqx.nn.MLP
    decoder: eqx.nn.MLP
    log_sigma: Float[Array, "N 2"]
    config: MLPCVAEConfig = eqx.field(static=True)

    def __init__(self, config: MLPCVAEConfig, key: jax.Array):
        n = config.n_agents
        scene_size = 7 * n
        latent_out = 2 * config.latent_size if config.latent == "continuous" else config.latent_size * config.n_categories
        decoder_out = n if config.latent == "continuous" else 2 * n
        k_post, k_prior, k_dec = jax.random.split(key, 3)

        def mlp(in_size, out_size, k):
            return eqx.nn.MLP(in_size, out_size, config.hidden_width, config.hidden_layers, activation=jnp.tanh, key=k)

        self.posterior = mlp(scene_size + 2 * n, latent_out, k_post)
        self.prior = mlp(scene_size, latent_out, k_prior)
        self.decoder = mlp(config.latent_dim + scene_size, decoder_out, k_dec)
        self.log_sigma = jnp.full((n, 2), math.log(config.sigma), dtype=float)  # strong dtype: no jit retrace
        self.config = config

    @classmethod
    def from_config(cls, values: dict[str, Any], key: jax.Array) -> "MLPCVAE":
        """Checkpoint protocol (``agents.checkpoint``): a fresh model from ``config.to_dict()`` output."""
        return cls(MLPCVAEConfig.from_dict(values), key)

    @property
    def history_steps(self) -> int:
        return self.HISTORY_STEPS

    @property
    def fixed_slots(self) -> int:
        return self.config.n_agents

    # -- scene encoding ---------------------------------------------------------------------------------------
    def scene_features(self, sample: SceneSample) -> Float[Array, "F"]:
        """``(7 N,)``: scaled ``[px, py, vx, vy, u_des_x, u_des_y, present]`` per slot, zero for absent slots."""
        c = self.config
        self._check_slots(sample)
        present = sample.present[:, None].astype(sample.states.dtype)
        per_agent = jnp.concatenate(
            [
                sample.states[:, :2] / c.position_scale,
                sample.states[:, 2:] / c.velocity_scale,
                sample.u_des / c.accel_scale,
            ],
            axis=-1,
        )
        return jnp.concatenate([per_agent * present, present], axis=-1).reshape(-1)

    def _check_slots(self, sample: SceneSample) -> None:
        if sample.states.ndim != 2 or sample.states.shape[0] != self.config.n_agents:
            raise ValueError(
                f"MLPCVAE expects one scene of {self.config.n_agents} agent slots (states (N, 4)); got states of shape "
                f"{sample.states.shape} (vmap over batches)"
            )

    def posterior_params(self, sample: SceneSample) -> Float[Array, "D"]:
        """Raw posterior parameters of q(z | s, u): ``[mu, log_var]`` (continuous) or flat logits (discrete)."""
        observed = (sample.u * sample.present[:, None] / self.config.accel_scale).reshape(-1)
        return self.posterior(jnp.concatenate([self.scene_features(sample), observed]))

    def prior_params(self, sample: SceneSample) -> Float[Array, "D"]:
        """Raw prior parameters of p(z | s), same layout as ``posterior_params``."""
        return self.prior(self.scene_features(sample))

    # -- latent ------------------------------------------------------------------------------------------------
    def _logits(self, params: Array) -> Float[Array, "V K"]:
        return jax.nn.log_softmax(params.reshape(self.config.latent_size, self.config.n_categories), axis=-1)

    def _gaussian(self, params: Array) -> tuple[Array, Array]:
        mean, log_var = jnp.split(params, 2)
        return mean, jnp.clip(log_var, -12.0, 6.0)

    def sample_latent(self, params: Array, key: jax.Array, relaxed: bool) -> Float[Array, "Z"]:
        """A draw of z ``(latent_dim,)``: reparameterised Gaussian, or Gumbel-softmax (``relaxed``) / one-hot."""
        if self.config.latent == "continuous":
            mean, log_var = self._gaussian(params)
            return mean + jnp.exp(0.5 * log_var) * jax.random.normal(key, mean.shape, mean.dtype)
        logits = self._logits(params)
        gumbel = jax.random.gumbel(key, logits.shape, logits.dtype)
        if relaxed:
            onehot = jax.nn.softmax((logits + gumbel) / self.config.gumbel_temperature, axis=-1)
        else:
            onehot = jax.nn.one_hot(jnp.argmax(logits + gumbel, axis=-1), self.config.n_categories, dtype=logits.dtype)
        return onehot.reshape(-1)

    def kl(self, posterior_params: Array, prior_params: Array) -> Float[Array, ""]:
        """KL(q(z | s, u) || p(z | s)) in nats (closed form for both latents)."""
        if self.config.latent == "continuous":
            return gaussian_kl(*self._gaussian(posterior_params), *self._gaussian(prior_params))
        log_q, log_p = self._logits(posterior_params), self._logits(prior_params)
        return jnp.sum(jnp.exp(log_q) * (log_q - log_p))

    # -- decoder and filter --------------------------------------------------------------------------------------
    def decode_gamma(self, z: Array, sample: SceneSample, key: jax.Array) -> Float[Array, "N"]:
        """gamma ``(N,)`` from z: ``activation(g(z, s))``; for the discrete latent raw gamma is drawn from the
        decoder's Gaussian for z (reparameterised with ``key``)."""
        c = self.config
        out = self.decoder(jnp.concatenate([z, self.scene_features(sample)]))
        if c.latent == "continuous":
            raw = out
        else:
            mean, log_std = jnp.split(out, 2)
            raw = mean + jnp.exp(jnp.clip(log_std, -9.0, 2.0)) * jax.random.normal(key, mean.shape, mean.dtype)
        return apply_activation(c.gamma_activation, raw, sample.present, c.filter.beta1, c.filter.gamma_margin)

    def filter_controls(self, gamma: Float[Array, "N"], sample: SceneSample) -> FilterResult:
        """Problem 2 on this scene with the given gamma: ``u_hat = proj(u_des; s, gamma)``."""
        return responsibility_filter(
            sample.u_des, sample.states, gamma, sample.present, sample.radii, self.filter_params,
            paths=sample.path, path_mask=sample.path_mask,
        )

    def sigma(self) -> Float[Array, "N 2"]:
        """Likelihood standard deviation per slot and axis (no gradient when ``sigma_mode == "fixed"``)."""
        log_sigma = jnp.clip(self.log_sigma, *LOG_SIGMA_RANGE)
        if self.config.sigma_mode == "fixed":
            log_sigma = jax.lax.stop_gradient(log_sigma)
        return jnp.exp(log_sigma)

    # -- the two paths ---------------------------------------------------------------------------------------------
    def reconstruct(self, key: jax.Array, sample: SceneSample, free_nats: float = 0.0) -> tuple[Array, Array, Array]:
        """Training path: z ~ q(z | s, u) -> gamma -> u_hat. Returns ``(u_hat (N, 2), gamma (N,), kl ())``; the KL
        (of the whole latent) is floored at ``free_nats``."""
        k_z, k_gamma = jax.random.split(key)
        q_params = self.posterior_params(sample)
        z = self.sample_latent(q_params, k_z, relaxed=True)
        gamma = self.decode_gamma(z, sample, k_gamma)
        u_hat = self.filter_controls(gamma, sample).u
        return u_hat, gamma, jnp.maximum(self.kl(q_params, self.prior_params(sample)), free_nats)

    def sample_gamma(self, key: jax.Array, sample: SceneSample, posterior: bool = False) -> Float[Array, "N"]:
        """One draw of gamma ``(N,)``: z from the prior p(z | s), or from the posterior q(z | s, u) (one-hot for the
        discrete latent, no relaxation)."""
        k_z, k_gamma = jax.random.split(key)
        params = self.posterior_params(sample) if posterior else self.prior_params(sample)
        z = self.sample_latent(params, k_z, relaxed=False)
        return self.decode_gamma(z, sample, k_gamma)

    def sample(self, key: jax.Array, sample: SceneSample, n: int) -> Prediction:
        """``n`` prior draws (one key each): ``gamma (n, N)``, ``u_hat (n, N, 2)``, ``slack (n,)``."""

        def one(k):
            gamma = self.sample_gamma(k, sample)
            result = self.filter_controls(gamma, sample)
            return Prediction(gamma=gamma, u_hat=result.u, slack=result.slack)

        return jax.vmap(one)(jax.random.split(key, n))
