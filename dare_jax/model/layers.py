"""Attention building blocks.

``neighbour_gather`` is the encoder's core: row c attends over the <= K rows
``nbr[c, :]``. Its gradient would naively be a scatter-add (slow on CPU); because the
neighbour table is symmetric (``graph_batch``), the transpose is itself a gather over the
reversed neighbour slots, so forward and backward both stream through memory.
"""

from __future__ import annotations

import math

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


class NeighbourAttention(nn.Module):
    """Multi-head attention of each row over its graph neighbours (no biases, as ARiADNE's)."""

    d: int
    heads: int

    @nn.compact
    def __call__(self, x, nbr, edge):
        c = x.shape[0]
        dh = self.d // self.heads
        proj = lambda name: nn.Dense(self.d, use_bias=False, name=name)(x).reshape(c, self.heads, dh)  # noqa: E731
        q, k, v = proj("query"), proj("key"), proj("value")
        kn = neighbour_gather(k, nbr)  # [C, K, H, dh]
        s = jnp.einsum("chd,ckhd->ckh", q, kn) / math.sqrt(dh)
        s = jnp.where(edge[:, :, None], s, NEG)
        p = jax.nn.softmax(s, axis=1)
        o = jnp.einsum("ckh,ckhd->chd", p, neighbour_gather(v, nbr)).reshape(c, self.d)
        return nn.Dense(self.d, use_bias=False, name="out")(o)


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
