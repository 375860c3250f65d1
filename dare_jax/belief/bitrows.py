"""Rows of bits packed into uint32 words, for whole-row logic on belief grids.

Bit j of a row lies in word j // 32 at position j % 32. A row of cells taken every k-th
cell (x = k J + r, "phase r") packs into one word for up to 32 columns, so a test over a
whole row of lattice nodes or voxels becomes a handful of word operations: the edge
table's line of sight and the frontier down-sampling use this instead of a gather per
cell.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

WORD = 32  # bits in one word of a row: bit j of a row is bit j % 32 of word j // 32


def shift_bits(words: jax.Array, a: int) -> jax.Array:
    """Rows of bits ``uint32[..., n]``: bit j of the result is bit j + a of ``words`` (0 where
    that falls outside the row). ``a`` is static, of either sign."""
    if a == 0:
        return words
    n = words.shape[-1]
    q, r = divmod(abs(a), WORD)
    zero = jnp.zeros(words.shape[:-1] + (q + 1,), words.dtype)
    if a > 0:  # bit j + a -> j
        w = jnp.concatenate([words, zero], -1)
        lo, hi = w[..., q:q + n], w[..., q + 1:q + n + 1]
        return lo if r == 0 else (lo >> np.uint32(r)) | (hi << np.uint32(WORD - r))
    w = jnp.concatenate([zero, words], -1)  # bit j - |a| -> j
    lo, hi = w[..., :n], w[..., 1:n + 1]
    return hi if r == 0 else (hi << np.uint32(r)) | (lo >> np.uint32(WORD - r))


def pack_bits(bits: jax.Array, axis: int = -1) -> jax.Array:
    """Bits along ``axis`` (m of them) -> uint32 words, ceil(m / 32), as the last axis: bit j
    in word j // 32. Packing along an axis other than the minor one keeps the loop
    vectorised over the minor axis (5x faster than moving the axis last first)."""
    axis = axis % bits.ndim
    m = bits.shape[axis]
    words = []
    for lo in range(0, m, WORD):  # no padding to whole words: a padded reduce is not vectorised
        part = jax.lax.slice_in_dim(bits, lo, min(lo + WORD, m), axis=axis).astype(jnp.uint32)
        shifts = jnp.arange(part.shape[axis], dtype=jnp.uint32).reshape((-1,) + (1,) * (bits.ndim - axis - 1))
        words.append(jnp.sum(part << shifts, axis=axis, dtype=jnp.uint32))
    return jnp.stack(words, -1)


def unpack_bits(words: jax.Array, m: int) -> jax.Array:
    """uint32[..., n] -> bool[..., m], the inverse of ``pack_bits``."""
    b = (words[..., :, None] >> jnp.arange(WORD, dtype=jnp.uint32)) & np.uint32(1)
    return b.reshape(words.shape[:-1] + (-1,))[..., :m].astype(jnp.bool_)


def row_mask(m: int) -> np.ndarray:
    """uint32[ceil(m / 32)]: the bits of columns 0..m-1."""
    bits = np.arange(-(-m // WORD) * WORD) < m
    return (bits.reshape(-1, WORD).astype(np.uint64) << np.arange(WORD, dtype=np.uint64)).sum(-1).astype(np.uint32)


def phase_words(bits: jax.Array, k: int, n_cols: int) -> jax.Array:
    """bool[H, W] -> uint32[H, k, ceil(n_cols / 32)]: word row (y, r) holds the cells
    x = k J + r, J < n_cols, as bit J (cells beyond W are 0)."""
    h, w = bits.shape
    cols = jnp.pad(bits, ((0, 0), (0, n_cols * k - w))) if n_cols * k >= w else bits[:, :n_cols * k]
    return pack_bits(cols.reshape(h, n_cols, k), axis=1)


def nth_set_bit(x: jax.Array, n: jax.Array) -> jax.Array:
    """uint32 position of the set bit of ``x`` with ``n`` set bits below it (binary search on
    popcounts; any position in 0..31 when there is none)."""
    pos = jnp.zeros(x.shape, jnp.uint32)
    n = n.astype(jnp.int32)
    for width in (16, 8, 4, 2, 1):
        c = jax.lax.population_count((x >> pos) & np.uint32((1 << width) - 1)).astype(jnp.int32)
        up = c <= n
        n = jnp.where(up, n - c, n)
        pos = jnp.where(up, pos + np.uint32(width), pos)
    return pos


def offset_phase_words(bits: jax.Array, k: int, x0: jax.Array, y0: jax.Array, reach: int,
                       n_rows: int, n_bits: int) -> jax.Array:
    """uint32[n_rows, k, ceil(n_bits / 32)]: bit J of word (Y, r) holds ``bits[y0 + Y, x0 + k J + r]``
    (0 off the grid), for J < n_bits. The offsets are dynamic, within
    ``-reach k <= x0, y0 <= (1 - reach) k`` (``reach`` static).

    x0 + k J + r = k (J - reach + c) + (t - k c) for t = x0 + reach k + r and c = t // k (0 or 1):
    the cells of phase r are the grid's phase t - k c moved up by ``reach - c`` bits. Both
    shifted copies of every phase are built statically, side by side in t, and the window
    is cut out of them with one ``dynamic_slice`` (under ``vmap`` a gather of a few thousand
    words, where moving the map itself would be a scatter or gather of every cell)."""
    h, w = bits.shape
    base = phase_words(bits, k, -(-w // k))  # [y, r, words]: bit J <- x = k J + r
    n_words = max(base.shape[-1], -(-n_bits // WORD))
    base = jnp.pad(base, ((0, 0), (0, 0), (0, n_words - base.shape[-1])))
    ext = jnp.concatenate([shift_bits(base, -reach), shift_bits(base, 1 - reach)], axis=1)  # [y, 2 k, words]
    ext = jnp.pad(ext, ((reach * k, max(0, k + n_rows - reach * k - h)), (0, 0), (0, 0)))
    return jax.lax.dynamic_slice(ext, (y0 + reach * k, x0 + reach * k, 0), (n_rows, k, n_words))
