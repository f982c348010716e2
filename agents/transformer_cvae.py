"""Sequence-conditioned responsibility CVAE (the paper's Sec. "Sequence-Conditioned Responsibility Prediction").

An AgentFormer-style transformer over the padded multi-agent history of one ``SceneSample``:

1. **Context encoder**: one token per (time, agent) of the last ``history_steps`` steps, flattened time-major
   (index ``t * N + n``); features ``[type, x, y, vx, vy, cos psi, sin psi]`` (scaled) are embedded, a sinusoidal
   time encoding is concatenated and projected; ``n_layers`` agent-aware self-attention layers (see
   ``agents.attention``). Unobserved tokens are masked as keys and only see themselves as queries.
2. **Prior** ``p(z | s_past)``: per-agent Gaussian from the masked time-mean of the agent's context tokens.
3. **Posterior** ``q(z | s_past, u)``: one token per agent embedding its observed control ``u`` at T, refined by
   ``n_layers`` decoder layers (self-attention among agents, cross-attention to the context), then a Gaussian head.
4. **Decoder**: one query per agent from ``z``, its pooled context and its current state / desired control,
   ``n_layers`` decoder layers, then a head giving the raw responsibility score -> ``gamma`` via
   ``resp_env.activations`` -> ``resp_env.filter.responsibility_filter`` -> ``u_hat``. With ``direct_u`` the same
   head predicts ``u_hat`` itself (the paper's "Direct u prediction" baseline; no filter).

All public functions take ONE scene (``SceneSample`` without batch axis); use ``jax.vmap`` for batches. No agent
slot embedding is used, so permuting agent slots permutes every output; padded slots cannot change present ones.

Shapes (N agent slots, Z latent size, K samples): ``gamma (N,)``, ``u_hat (N, 2)``, latent means / log-variances
``(N, Z)``; ``sample`` returns a ``Prediction`` with ``gamma (K, N)``, ``u_hat (K, N, 2)``.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from agents.attention import DecoderLayer, EncoderLayer, _dense
from agents.config import DictConfig
from agents.model import Prediction, ResponsibilityModel, gaussian_kl
from resp_env.activations import ACTIVATIONS, apply_activation
from resp_env.cbf import CBFParams
from resp_env.filter import FilterParams, FilterResult, responsibility_filter
from resp_env.free_flow import FreeFlowProfile
from resp_env.sample import SceneSample

TRANSFORMER_FILTER = FilterParams(iterations=12, cbf=CBFParams(a1=4.0, a2=4.0, margin=0.0))
SIGMA_FLOOR = 0.02  # m/s^2: a learned decoder std below this would let the NLL diverge on exact fits
TOKEN_FEATURES = 7  # type, x, y, vx, vy, cos psi, sin psi
AGENT_FEATURES = 8  # px, py, vx, vy, u_des x, u_des y, radius, type


@dataclasses.dataclass(frozen=True)
class TransformerCVAEConfig(DictConfig):
    """Architecture, inputs and filter of the model (JSON round-trippable; stored with every checkpoint). How it is
    trained (epochs, batch, learning rate, KL schedule, ...) is ``training.transformer.train.TransformerTrainConfig``.

    Paper defaults (Sec. V-B): 4 layers, 8 heads, embedding 64, hidden 256, latent 32, history 30 steps (3 s).
    ``quick()`` is a CPU-sized variant. ``sigma`` is the decoder's std of ``p(u | s, z)`` (m/s^2): fixed, or the
    initial value when ``learn_sigma`` (learned per axis, floored at ``SIGMA_FLOOR``). ``desired``,
    ``desired_gain`` and ``desired_profile`` (a ``free_flow`` policy's road, ``None`` otherwise): the desired policy
    whose ``u_des`` the filter projects (the data's), stored whole so that ``model.desired`` acts as trained.

    Filter (``filter``, a ``FilterParams``): CBF gains ``a1 = a2 = 4`` (1/s), no margin, 12 iterations: with these
    gains the filter leaves recorded controls of non-closing pairs as they are, so it binds only on genuinely
    closing pairs (the constraint activity that chose them: docs/measured.md). ``filter.cbf.kind`` /
    ``alpha`` / ``horizon_s`` choose the constraint family of ``resp_env.cbf`` (the cone kinds bind where
    somebody must yield).
    """

    n_layers: int = 4
    n_heads: int = 8
    embed: int = 64
    hidden: int = 256
    latent: int = 32
    history_steps: int = 30
    activation: str = "tanh"
    direct_u: bool = False
    desired: str = "linear_feedback"
    desired_gain: float = 0.5
    desired_profile: FreeFlowProfile | None = dataclasses.field(default=None, metadata={"json": FreeFlowProfile})
    position_scale: float = 10.0
    velocity_scale: float = 10.0
    control_scale: float = 1.0
    sigma: float = 0.5
    learn_sigma: bool = False
    filter: FilterParams = dataclasses.field(default_factory=lambda: TRANSFORMER_FILTER)

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"unknown gamma activation {self.activation!r}; choose one of {', '.join(ACTIVATIONS)}")
        if self.embed % self.n_heads:
            raise ValueError(f"embed {self.embed} must be divisible by n_heads {self.n_heads}")

    @staticmethod
    def quick(**overrides: Any) -> "TransformerCVAEConfig":
        """An architecture that trains in minutes on 2 CPU cores."""
        base = dict(n_layers=2, n_heads=4, embed=32, hidden=64, latent=8, history_steps=10, learn_sigma=True)
        base.update(overrides)
        return TransformerCVAEConfig(**base)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)


class Context(eqx.Module):
    """Encoded history of one scene: ``memory (T*N, d)``, ``memory_valid (T*N,)``, ``memory_agent (T*N,)``
    (slot of each token), ``summary (N, d)`` (per-agent pooled context) and ``present (N,)``."""

    memory: Float[Array, "M d"]
    memory_valid: Bool[Array, "M"]
    memory_agent: Array
    summary: Float[Array, "N d"]
    present: Bool[Array, "N"]


def time_encoding(n_steps: int, dim: int) -> np.ndarray:
    """Sinusoidal encoding of step offsets ``-(n_steps-1) .. 0`` (the conditioning time is 0): ``(n_steps, dim)``."""
    offsets = np.arange(n_steps, dtype=np.float64) - (n_steps - 1)
    freqs = np.exp(-np.log(1000.0) * np.arange(0, dim, 2) / dim)
    angles = offsets[:, None] * freqs[None, :]
    enc = np.zeros((n_steps, dim))
    enc[:, 0::2] = np.sin(angles)
    enc[:, 1::2] = np.cos(angles)[:, : dim // 2]
    return enc.astype(np.float32)


class _MLP(eqx.Module):
    layers: tuple[eqx.nn.Linear, ...]

    def __init__(self, sizes: list[int], *, key: PRNGKeyArray):
        keys = jax.random.split(key, len(sizes) - 1)
        self.layers = tuple(eqx.nn.Linear(a, b, key=k) for a, b, k in zip(sizes[:-1], sizes[1:], keys))

    def __call__(self, x: Array) -> Array:
        for layer in self.layers[:-1]:
            x = jax.nn.gelu(_dense(layer, x))
        return _dense(self.layers[-1], x)


class TransformerCVAE(ResponsibilityModel):
    """The responsibility transformer CVAE (or its direct-u variant). Build with ``TransformerCVAE(config, key)``;
    ``output_bias`` is the initial bias of the gamma head (an initialisation choice of training, not part of the
    architecture): with ``none``/``clip*`` activations and ``desired="constant_acceleration"`` a large initial
    gamma starts the model at ``u ~= u_des`` (gamma 10: ``u = 0.99 u_des``) instead of at constant velocity."""

    token_embed: eqx.nn.Linear
    token_project: eqx.nn.Linear
    encoder: tuple[EncoderLayer, ...]
    encoder_norm: eqx.nn.LayerNorm
    prior_head: _MLP
    posterior_embed: _MLP
    posterior_layers: tuple[DecoderLayer, ...]
    posterior_head: _MLP
    decoder_embed: _MLP
    decoder_layers: tuple[DecoderLayer, ...]
    decoder_norm: eqx.nn.LayerNorm
    output_head: _MLP
    log_sigma: Float[Array, "2"]
    config: TransformerCVAEConfig = eqx.field(static=True)

    KIND: ClassVar[str] = "transformer_cvae"

    def __init__(self, config: TransformerCVAEConfig, key: PRNGKeyArray, output_bias: float = 0.0):
        c = config
        keys = iter(jax.random.split(key, 16 + 3 * c.n_layers))
        d = c.embed
        self.token_embed = eqx.nn.Linear(TOKEN_FEATURES, d, key=next(keys))
        self.token_project = eqx.nn.Linear(2 * d, d, key=next(keys))
        self.encoder = tuple(EncoderLayer(d, c.n_heads, c.hidden, key=next(keys)) for _ in range(c.n_layers))
        self.encoder_norm = eqx.nn.LayerNorm(d)
        self.prior_head = _MLP([d, c.hidden, 2 * c.latent], key=next(keys))
        self.posterior_embed = _MLP([2 + AGENT_FEATURES + d, c.hidden, d], key=next(keys))
        self.posterior_layers = tuple(DecoderLayer(d, c.n_heads, c.hidden, key=next(keys)) for _ in range(c.n_layers))
        self.posterior_head = _MLP([d, c.hidden, 2 * c.latent], key=next(keys))
        self.decoder_embed = _MLP([c.latent + AGENT_FEATURES + d, c.hidden, d], key=next(keys))
        self.decoder_layers = tuple(DecoderLayer(d, c.n_heads, c.hidden, key=next(keys)) for _ in range(c.n_layers))
        self.decoder_norm = eqx.nn.LayerNorm(d)
        head = _MLP([d, c.hidden, 2 if c.direct_u else 1], key=next(keys))
        if not c.direct_u and output_bias:
            head = eqx.tree_at(lambda m: m.layers[-1].bias, head, jnp.full((1,), output_bias, jnp.float32))
        self.output_head = head
        self.log_sigma = jnp.full((2,), np.log(max(c.sigma - SIGMA_FLOOR, 1e-3)), jnp.float32)
        self.config = config

    @classmethod
    def from_config(cls, values: dict[str, Any], key: PRNGKeyArray) -> "TransformerCVAE":
        """Checkpoint protocol (``agents.checkpoint``): a fresh model from ``config.to_dict()`` output."""
        return cls(TransformerCVAEConfig.from_dict(values), key)

    @property
    def predicts_gamma(self) -> bool:
        return not self.config.direct_u

    @property
    def history_steps(self) -> int:
        return self.config.history_steps

    # -- encoder -----------------------------------------------------------------------------------------------
    def encode_context(self, sample: SceneSample) -> Context:
        """Encode the last ``history_steps`` steps of ``sample.history`` (one scene)."""
        c = self.config
        hist = sample.history[-c.history_steps :]
        mask = sample.history_mask[-c.history_steps :]
        n_steps, n_agents = mask.shape
        if n_steps != c.history_steps:
            raise ValueError(f"sample has {n_steps} history steps; the model needs {c.history_steps}")
        feats = jnp.concatenate(
            [
                hist[..., 0:1],
                hist[..., 1:3] / c.position_scale,
                hist[..., 3:5] / c.velocity_scale,
                jnp.cos(hist[..., 5:6]),
                jnp.sin(hist[..., 5:6]),
            ],
            axis=-1,
        )
        feats = jnp.where(mask[..., None] & jnp.isfinite(feats), feats, 0.0).reshape(n_steps * n_agents, -1)
        emb = _dense(self.token_embed, feats)
        times = jnp.repeat(jnp.asarray(time_encoding(n_steps, c.embed), emb.dtype), n_agents, axis=0)
        x = _dense(self.token_project, jnp.concatenate([emb, times], axis=-1))
        valid = mask.reshape(-1)
        agent = jnp.tile(jnp.arange(n_agents), n_steps)
        same = agent[:, None] == agent[None, :]
        eye = jnp.eye(n_steps * n_agents, dtype=bool)
        allowed = valid[None, :] | eye
        for layer in self.encoder:
            x = layer(x, same, allowed)
        x = jax.vmap(self.encoder_norm)(x)
        x = jnp.where(valid[:, None], x, 0.0)
        per_agent = x.reshape(n_steps, n_agents, -1)
        counts = jnp.maximum(mask.sum(0), 1)[:, None]
        summary = per_agent.sum(0) / counts
        present = sample.present & mask.any(0)
        return Context(memory=x, memory_valid=valid, memory_agent=agent, summary=summary, present=present)

    def _agent_features(self, sample: SceneSample) -> Float[Array, "N 8"]:
        c = self.config
        s = sample.states
        feats = jnp.concatenate(
            [
                s[:, :2] / c.position_scale,
                s[:, 2:] / c.velocity_scale,
                sample.u_des / c.control_scale,
                sample.radii[:, None],
                sample.history[-1, :, 0:1],
            ],
            axis=-1,
        )
        return jnp.where(sample.present[:, None] & jnp.isfinite(feats), feats, 0.0)

    def _masks(self, ctx: Context) -> tuple[Array, Array, Array, Array]:
        n_agents = ctx.summary.shape[0]
        slots = jnp.arange(n_agents)
        self_same = slots[:, None] == slots[None, :]
        self_allowed = ctx.present[None, :] | self_same
        cross_same = slots[:, None] == ctx.memory_agent[None, :]
        cross_allowed = jnp.broadcast_to(ctx.memory_valid[None, :], cross_same.shape)
        return self_same, self_allowed, cross_same, cross_allowed

    def _refine(self, layers: tuple[DecoderLayer, ...], x: Array, ctx: Context) -> Array:
        masks = self._masks(ctx)
        for layer in layers:
            x = layer(x, ctx.memory, *masks)
        return x

    @staticmethod
    def _gaussian(raw: Array) -> tuple[Array, Array]:
        mean, log_var = jnp.split(raw, 2, axis=-1)
        return mean, jnp.clip(log_var, -10.0, 6.0)

    def prior(self, ctx: Context) -> tuple[Float[Array, "N Z"], Float[Array, "N Z"]]:
        """``p(z | s_past)``: per-agent mean and log-variance."""
        return self._gaussian(self.prior_head(ctx.summary))

    def posterior(self, ctx: Context, sample: SceneSample) -> tuple[Float[Array, "N Z"], Float[Array, "N Z"]]:
        """``q(z | s_past, u)`` from the observed control ``sample.u``."""
        c = self.config
        u = jnp.where(sample.present[:, None] & jnp.isfinite(sample.u), sample.u / c.control_scale, 0.0)
        x = self.posterior_embed(jnp.concatenate([u, self._agent_features(sample), ctx.summary], axis=-1))
        x = self._refine(self.posterior_layers, x, ctx)
        return self._gaussian(self.posterior_head(x))

    # -- decoder -----------------------------------------------------------------------------------------------
    def raw_output(self, ctx: Context, sample: SceneSample, z: Float[Array, "N Z"]) -> Float[Array, "N out"]:
        """Decoder head before the activation: ``(N, 1)`` raw gamma scores, or ``(N, 2)`` controls (direct_u)."""
        x = self.decoder_embed(jnp.concatenate([z, self._agent_features(sample), ctx.summary], axis=-1))
        x = self._refine(self.decoder_layers, x, ctx)
        return self.output_head(jax.vmap(self.decoder_norm)(x))

    def decode(self, ctx: Context, sample: SceneSample, z: Float[Array, "N Z"]) -> Prediction:
        """``z -> gamma -> filter -> u_hat`` (or ``z -> u_hat`` for ``direct_u``) for one z: a ``Prediction`` without
        the sample axis (``gamma (N,)``, ``u_hat (N, 2)``, ``slack ()``). Absent agents get ``u_hat = 0``."""
        c = self.config
        raw = self.raw_output(ctx, sample, z)
        present = sample.present
        if c.direct_u:
            u_hat = jnp.where(present[:, None], raw * c.control_scale, 0.0)
            return Prediction(gamma=jnp.zeros(present.shape, u_hat.dtype), u_hat=u_hat, slack=jnp.zeros((), u_hat.dtype))
        gamma = self._gamma(raw, present)
        result: FilterResult = responsibility_filter(
            jnp.where(present[:, None], sample.u_des, 0.0), sample.states, gamma, present, sample.radii,
            self.filter_params, paths=sample.path, path_mask=sample.path_mask,
        )
        return Prediction(gamma=gamma, u_hat=result.u, slack=result.slack)

    def _gamma(self, raw: Float[Array, "N 1"], present: Array) -> Float[Array, "N"]:
        f = self.config.filter
        return apply_activation(self.config.activation, raw[:, 0], present, f.beta1, f.gamma_margin)

    @staticmethod
    def _draw(key: PRNGKeyArray, mean: Array, log_var: Array, shape: tuple = ()) -> Array:
        return mean + jnp.exp(0.5 * log_var) * jax.random.normal(key, shape + mean.shape, mean.dtype)

    # -- sampling ----------------------------------------------------------------------------------------------
    def sample(self, key: PRNGKeyArray, sample: SceneSample, n: int) -> Prediction:
        """Draw ``n`` z from the prior (context encoded once) and decode each: ``gamma (n, N)``, ``u_hat (n, N, 2)``,
        ``slack (n,)``."""
        ctx = self.encode_context(sample)
        z = self._draw(key, *self.prior(ctx), (n,))
        return jax.vmap(lambda zz: self.decode(ctx, sample, zz))(z)

    def sample_gamma(self, key: PRNGKeyArray, sample: SceneSample, posterior: bool = False) -> Float[Array, "N"]:
        """One gamma draw ``(N,)`` (prior, or posterior given ``sample.u``) without solving the filter."""
        if self.config.direct_u:
            raise ValueError("a direct-u transformer predicts controls, not gamma")
        ctx = self.encode_context(sample)
        # The same draw as ``sample(key, sample, 1)``: gamma alone equals that prediction's gamma.
        z = self._draw(key, *(self.posterior(ctx, sample) if posterior else self.prior(ctx)), (1,))[0]
        return self._gamma(self.raw_output(ctx, sample, z), sample.present)

    def prior_mean_prediction(self, sample: SceneSample) -> Prediction:
        """Deterministic prediction at the prior mean (for tests and plots), without the sample axis."""
        ctx = self.encode_context(sample)
        mean, _ = self.prior(ctx)
        return self.decode(ctx, sample, mean)

    def sigma(self) -> Float[Array, "1 2"]:
        """Std of ``p(u | s, z)`` (m/s^2), shape ``(1, 2)`` (broadcasts over agent slots): learned per axis when
        ``config.learn_sigma``, else the fixed ``config.sigma``."""
        if self.config.learn_sigma:
            return (SIGMA_FLOOR + jnp.exp(self.log_sigma))[None, :]
        return jnp.full((1, 2), self.config.sigma)

    def reconstruct(self, key: PRNGKeyArray, sample: SceneSample, free_nats: float = 0.0) -> tuple[Array, Array, Array]:
        """Training path of ``training.losses``: z ~ q(z | s, u) -> u_hat. Returns ``(u_hat (N, 2), gamma (N,),
        kl ())`` with the KL summed over present agents (each floored at ``free_nats``)."""
        terms = self.training_terms(sample, key)
        kl = gaussian_kl(terms["posterior_mean"], terms["posterior_log_var"], terms["prior_mean"], terms["prior_log_var"])
        kl = jnp.maximum(kl, free_nats)
        return terms["u_hat"], terms["gamma"], jnp.sum(jnp.where(terms["present"], kl, 0.0))

    def training_terms(self, sample: SceneSample, key: PRNGKeyArray) -> dict[str, Array]:
        """Quantities for the ELBO of one scene with one reparameterised posterior draw.

        Returns ``u_hat (N, 2)``, ``gamma (N,)``, ``posterior_mean/log_var``, ``prior_mean/log_var`` ``(N, Z)`` and
        ``present (N,)`` (agents whose terms count).
        """
        ctx = self.encode_context(sample)
        p_mean, p_log_var = self.prior(ctx)
        q_mean, q_log_var = self.posterior(ctx, sample)
        z = self._draw(key, q_mean, q_log_var)
        pred = self.decode(ctx, sample, z)
        return dict(
            u_hat=pred.u_hat,
            gamma=pred.gamma,
            posterior_mean=q_mean,
            posterior_log_var=q_log_var,
            prior_mean=p_mean,
            prior_log_var=p_log_var,
            present=ctx.present,
        )

