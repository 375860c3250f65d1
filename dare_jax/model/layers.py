"""Attention building blocks.

``neighbour_gather`` is the encoder's core: row c attends over the <= K rows
``nbr[c, :]``. Its gradient would naively be a scatter-add (slow on CPU); because the
neighbour table is symmetric (``graph_batch``), the transpose is itself a gather over the
reversed neighbour slots, so forward and backward both stream through memory.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

NEG = -1e9  # masked attention logit (finite: a fully masked row becomes uniform, never NaN)


def _pad_row(x: jax.Array) -> jax.Array:
    return jnp.concatenate([x, jnp.zeros((1,) + x.shape[1:], x.dtype)], 0)


@jax.custom_vjp
def neighbour_gather(x: jax.Array, nbr: jax.Array) -> jax.Array:
    """``x[nbr]`` with a zero row at index C = len(x): [C, ...] x int[C, K] -> [C, K, ...]."""
    return _pad_row(x)[nbr]


def _ng_fwd(x, nbr):
    return neighbour_gather(x, nbr), nbr


def _ng_bwd(nbr, ct):
    # dx[m] = sum_{(c, k): nbr[c, k] = m} ct[c, k]; with a symmetric table those (c, k) are
    # (nbr[m, j], K-1-j) for the real neighbours j of m
    kk = nbr.shape[1]
    flipped = _pad_row(ct[:, ::-1])
    dx = flipped[nbr, jnp.arange(kk)[None, :]].sum(1)
    return dx, None


neighbour_gather.defvjp(_ng_fwd, _ng_bwd)


def gather_attention(q, k, v, nbr, edge):
    """Row c attends over rows nbr[c, :] where edge (gathers). q, k, v [C, H, dh]."""
    kn = neighbour_gather(k, nbr)  # [C, K, H, dh]
    s = jnp.einsum("chd,ckhd->ckh", q, kn) / math.sqrt(q.shape[-1])
    s = jnp.where(edge[:, :, None], s, NEG)
    p = jax.nn.softmax(s, axis=1)
    return jnp.einsum("ckh,ckhd->chd", p, neighbour_gather(v, nbr))


def _windows(x, block: int):
    """[C, ...] -> [C / T, 3T, ...]: block b sees rows bT - T .. bT + 2T - 1 (zeros outside)."""
    c = x.shape[0]
    nb = c // block
    xp = jnp.pad(x, ((block, block),) + ((0, 0),) * (x.ndim - 1))
    parts = [xp[i * block: i * block + c].reshape((nb, block) + x.shape[1:]) for i in range(3)]
    return jnp.concatenate(parts, 1)


def band_bias(band: jax.Array) -> jax.Array:
    """Additive logits [C / T, 1, T, 3T] (0 = edge, NEG = none) of a band mask, computed once
    per encoder call and shared by its layers."""
    c, w = band.shape
    block = w // 3
    return jnp.where(band.reshape(c // block, 1, block, w), 0.0, NEG).astype(jnp.float32)


def band_attention(q, k, v, bias):
    """The same function as ``gather_attention`` as dense [T x 3T] blocks (see graph_batch);
    ``bias`` from ``band_bias``. Heads-major layouts keep XLA's batched matmuls fast."""
    c, h, dh = q.shape
    nb, _, block, _ = bias.shape
    qb = q.reshape(nb, block, h, dh).transpose(0, 2, 1, 3)
    kw = _windows(k, block).transpose(0, 2, 3, 1)  # [nb, h, dh, 3T]
    vw = _windows(v, block).transpose(0, 2, 1, 3)  # [nb, h, 3T, dh]
    s = jnp.matmul(qb, kw).astype(jnp.float32) * (1.0 / math.sqrt(dh)) + bias
    p = jax.nn.softmax(s, axis=-1).astype(q.dtype)
    return jnp.matmul(p, vw).transpose(0, 2, 1, 3).reshape(c, h, dh)


class NeighbourAttention(nn.Module):
    """Multi-head attention of each row over its graph neighbours (no biases, as ARiADNE's).

    ``bias`` (``band_bias``) given: the blocked dense form (fast on CPU); else the gather form.
    ``dtype``: the matmuls' compute type (bfloat16 for mixed-precision training); the
    softmax stays float32, parameters float32."""

    d: int
    heads: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, nbr, edge, bias=None):
        c = x.shape[0]
        dh = self.d // self.heads
        proj = lambda name: nn.Dense(self.d, use_bias=False, dtype=self.dtype, name=name)(x).reshape(c, self.heads, dh)  # noqa: E731
        q, k, v = proj("query"), proj("key"), proj("value")
        o = band_attention(q, k, v, bias) if bias is not None else gather_attention(q, k, v, nbr, edge)
        return nn.Dense(self.d, use_bias=False, dtype=self.dtype, name="out")(o.reshape(c, self.d))


class RobotAttention(nn.Module):
    """Each graph's robot row attends over all valid rows of its graph (segment softmax)."""

    d: int
    heads: int

    @nn.compact
    def __call__(self, query, x, graph, valid):
        g, c = query.shape[0], x.shape[0]
        dh = self.d // self.heads
        q = nn.Dense(self.d, use_bias=False, name="query")(query).reshape(g, self.heads, dh)
        k = nn.Dense(self.d, use_bias=False, name="key")(x).reshape(c, self.heads, dh)
        v = nn.Dense(self.d, use_bias=False, name="value")(x).reshape(c, self.heads, dh)
        s = jnp.einsum("chd,chd->ch", q[graph], k) / math.sqrt(dh)
        s = jnp.where(valid[:, None], s, NEG)
        m = jax.lax.stop_gradient(jax.ops.segment_max(s, graph, num_segments=g))
        e = jnp.exp(s - m[graph]) * valid[:, None]
        z = jax.ops.segment_sum(e, graph, num_segments=g)
        p = e / z[graph]
        o = jax.ops.segment_sum(p[:, :, None] * v, graph, num_segments=g).reshape(g, self.d)
        return nn.Dense(self.d, use_bias=False, name="out")(o)


class MultiHeadAttention(nn.Module):
    """torch.nn.MultiheadAttention semantics (biases, dropout on the weights), batch first.

    ``mask`` bool[Tq, Tk]: True = may attend.
    """

    d: int
    heads: int
    dropout: float = 0.0

    @nn.compact
    def __call__(self, x, mem, mask=None, train: bool = False):
        b, tq, _ = x.shape
        tk = mem.shape[1]
        dh = self.d // self.heads
        q = nn.Dense(self.d, name="query")(x).reshape(b, tq, self.heads, dh)
        k = nn.Dense(self.d, name="key")(mem).reshape(b, tk, self.heads, dh)
        v = nn.Dense(self.d, name="value")(mem).reshape(b, tk, self.heads, dh)
        s = jnp.einsum("bqhd,bkhd->bhqk", q, k) / math.sqrt(dh)
        if mask is not None:
            s = jnp.where(mask[None, None], s, NEG)
        p = jax.nn.softmax(s, axis=-1)
        p = nn.Dropout(self.dropout, deterministic=not train)(p)
        o = jnp.einsum("bhqk,bkhd->bqhd", p, v).reshape(b, tq, self.d)
        return nn.Dense(self.d, name="out")(o)
