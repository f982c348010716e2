"""Agent-aware attention blocks (AgentFormer, Yuan et al. 2021) for padded multi-agent token sets.

A token belongs to one agent slot. Attention scores between tokens of the *same* agent use one pair of query/key
projections, scores between tokens of *different* agents another; values are shared. Agent identity enters only
through that same/other mask (no slot embedding), so the blocks are equivariant under permutations of agent slots.

Masking never produces NaN: disallowed scores are set to a large finite negative number (not ``-inf``) before the
softmax, so a query row with no allowed key degrades to a finite uniform average; callers additionally let every
self-attention query see itself, so no row of a present token is ever empty. Masked keys get exactly zero weight in
float32 (``exp(-1e9)`` underflows), so padded tokens cannot change present tokens' outputs.

Shapes: queries ``(Lq, d)``, keys/values ``(Lk, d)``, ``same_agent (Lq, Lk)``, ``allowed (Lq, Lk)`` (booleans).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray

MASKED_SCORE = -1e9


def _dense(layer: eqx.nn.Linear, x: Array) -> Array:
    """Apply a Linear to a stack of vectors ``(L, d_in) -> (L, d_out)`` with one matmul."""
    out = x @ layer.weight.T
    return out + layer.bias if layer.bias is not None else out


class AgentAwareAttention(eqx.Module):
    """Multi-head attention with separate (query, key) projections for same-agent and other-agent pairs."""

    query: eqx.nn.Linear  # d -> 2d: [q_same, q_other]
    key: eqx.nn.Linear  # d -> 2d: [k_same, k_other]
    value: eqx.nn.Linear
    out: eqx.nn.Linear
    n_heads: int = eqx.field(static=True)

    def __init__(self, embed: int, n_heads: int, *, key: PRNGKeyArray):
        if embed % n_heads:
            raise ValueError(f"embedding size {embed} is not divisible by {n_heads} heads")
        kq, kk, kv, ko = jax.random.split(key, 4)
        self.query = eqx.nn.Linear(embed, 2 * embed, key=kq)
        self.key = eqx.nn.Linear(embed, 2 * embed, key=kk)
        self.value = eqx.nn.Linear(embed, embed, key=kv)
        self.out = eqx.nn.Linear(embed, embed, key=ko)
        self.n_heads = n_heads

    def __call__(
        self,
        x_q: Float[Array, "Lq d"],
        x_kv: Float[Array, "Lk d"],
        same_agent: Bool[Array, "Lq Lk"],
        allowed: Bool[Array, "Lq Lk"],
    ) -> Float[Array, "Lq d"]:
        lq, d = x_q.shape
        lk = x_kv.shape[0]
        h = self.n_heads
        dh = d // h
        q = _dense(self.query, x_q).reshape(lq, 2, h, dh)
        k = _dense(self.key, x_kv).reshape(lk, 2, h, dh)
        v = _dense(self.value, x_kv).reshape(lk, h, dh)
        scores = jnp.einsum("qshd,kshd->shqk", q, k) / jnp.sqrt(jnp.asarray(dh, x_q.dtype))
        scores = jnp.where(same_agent[None], scores[0], scores[1])
        scores = jnp.where(allowed[None], scores, MASKED_SCORE)
        weights = jax.nn.softmax(scores, axis=-1)
        mixed = jnp.einsum("hqk,khd->qhd", weights, v).reshape(lq, d)
        return _dense(self.out, mixed)


class FeedForward(eqx.Module):
    inner: eqx.nn.Linear
    outer: eqx.nn.Linear

    def __init__(self, embed: int, hidden: int, *, key: PRNGKeyArray):
        k1, k2 = jax.random.split(key)
        self.inner = eqx.nn.Linear(embed, hidden, key=k1)
        self.outer = eqx.nn.Linear(hidden, embed, key=k2)

    def __call__(self, x: Float[Array, "L d"]) -> Float[Array, "L d"]:
        return _dense(self.outer, jax.nn.gelu(_dense(self.inner, x)))


def _layer_norm(norm: eqx.nn.LayerNorm, x: Array) -> Array:
    return jax.vmap(norm)(x)


class EncoderLayer(eqx.Module):
    """Pre-norm self-attention + feed-forward over one token set."""

    attention: AgentAwareAttention
    feed_forward: FeedForward
    norm_attention: eqx.nn.LayerNorm
    norm_feed_forward: eqx.nn.LayerNorm

    def __init__(self, embed: int, n_heads: int, hidden: int, *, key: PRNGKeyArray):
        ka, kf = jax.random.split(key)
        self.attention = AgentAwareAttention(embed, n_heads, key=ka)
        self.feed_forward = FeedForward(embed, hidden, key=kf)
        self.norm_attention = eqx.nn.LayerNorm(embed)
        self.norm_feed_forward = eqx.nn.LayerNorm(embed)

    def __call__(self, x: Float[Array, "L d"], same_agent: Bool[Array, "L L"], allowed: Bool[Array, "L L"]) -> Array:
        y = _layer_norm(self.norm_attention, x)
        x = x + self.attention(y, y, same_agent, allowed)
        return x + self.feed_forward(_layer_norm(self.norm_feed_forward, x))


class DecoderLayer(eqx.Module):
    """Pre-norm self-attention among agent queries, cross-attention to a memory, feed-forward."""

    self_attention: AgentAwareAttention
    cross_attention: AgentAwareAttention
    feed_forward: FeedForward
    norm_self: eqx.nn.LayerNorm
    norm_cross: eqx.nn.LayerNorm
    norm_feed_forward: eqx.nn.LayerNorm

    def __init__(self, embed: int, n_heads: int, hidden: int, *, key: PRNGKeyArray):
        ks, kc, kf = jax.random.split(key, 3)
        self.self_attention = AgentAwareAttention(embed, n_heads, key=ks)
        self.cross_attention = AgentAwareAttention(embed, n_heads, key=kc)
        self.feed_forward = FeedForward(embed, hidden, key=kf)
        self.norm_self = eqx.nn.LayerNorm(embed)
        self.norm_cross = eqx.nn.LayerNorm(embed)
        self.norm_feed_forward = eqx.nn.LayerNorm(embed)

    def __call__(
        self,
        x: Float[Array, "N d"],
        memory: Float[Array, "M d"],
        self_same: Bool[Array, "N N"],
        self_allowed: Bool[Array, "N N"],
        cross_same: Bool[Array, "N M"],
        cross_allowed: Bool[Array, "N M"],
    ) -> Float[Array, "N d"]:
        y = _layer_norm(self.norm_self, x)
        x = x + self.self_attention(y, y, self_same, self_allowed)
        x = x + self.cross_attention(_layer_norm(self.norm_cross, x), memory, cross_same, cross_allowed)
        return x + self.feed_forward(_layer_norm(self.norm_feed_forward, x))
