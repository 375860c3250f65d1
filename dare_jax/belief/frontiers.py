"""Frontier detection and 1.6 m down-sampling (docs/semantics.md, "Frontiers and utility").

A frontier cell is a free belief cell with 2..7 unknown cells among its 8 neighbours
(outside the map counts as not unknown). Frontier cells are grouped into voxels of
``voxel_cells`` cells aligned to the start cell (voxel index ``floor((cell - start) /
voxel_cells)`` per axis, i.e. ``floor(world / 1.6 m)``); each voxel keeps one point: its
frontier cell closest to the voxel's lower corner (ties: row-major order). The points go
into a fixed-size list with a mask, a count and an explicit overflow flag.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.belief.bitrows import WORD, nth_set_bit, offset_phase_words, row_mask
from dare_jax.belief.types import Frontiers
from dare_jax.core.cells import FREE, UNKNOWN
from dare_jax.core.config import EnvConfig


def frontier_cells(belief: jax.Array) -> jax.Array:
    """bool[H, W] frontier cells of a belief grid."""
    unk = jnp.pad(belief == UNKNOWN, 1, constant_values=False).astype(jnp.int32)
    h, w = belief.shape
    n = sum(unk[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
            for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dx, dy) != (0, 0))
    return (belief == FREE) & (n >= 2) & (n <= 7)


@functools.lru_cache(maxsize=None)
def _inner_rank(v: int) -> np.ndarray:
    """Rank of each in-voxel offset (row-major flat index) by distance to the lower corner."""
    iy, ix = np.divmod(np.arange(v * v), v)
    order = np.lexsort((np.arange(v * v), ix ** 2 + iy ** 2))  # distance, then row-major
    rank = np.empty(v * v, np.int32)
    rank[order] = np.arange(v * v)
    return rank


@functools.lru_cache(maxsize=None)
def _rank_order(v: int) -> tuple[int, ...]:
    """In-voxel offsets (row-major flat index) from the lowest rank to the highest."""
    return tuple(np.argsort(_inner_rank(v)).tolist())


def downsample(front: jax.Array, start: jax.Array, cfg: EnvConfig) -> Frontiers:
    """Down-sample a frontier mask bool[H, W] to padded points, voxels aligned to ``start``.

    Works on packed bit rows (``dare_jax.belief.bitrows``): a word holds one in-voxel column
    of up to 32 voxels of a voxel row, so choosing every voxel's point and listing the
    voxels that have one are a few hundred word operations instead of a pass with a
    gather or scatter per cell.
    """
    v = cfg.voxel_cells
    vh, vw = cfg.voxels_h, cfg.voxels_w
    n_words = -(-vw // WORD)
    # The canvas of voxels: canvas cell (X, Y) is map cell (X - px, Y - py), voxel boundaries on multiples of v.
    px = (v - start[0] % v) % v
    py = (v - start[1] % v) % v
    q = offset_phase_words(front, v, -px, -py, 1, vh * v, vw)  # [Y, ix, words]: bit vx <- canvas (v vx + ix, Y)
    q = q.reshape(vh, v, v, n_words)  # [vy, iy, ix, words]
    # each voxel's point: its frontier cell of lowest rank
    n_code = max(1, (v * v - 1).bit_length())
    left = jnp.full((vh, n_words), np.uint32(0xFFFFFFFF))
    code = [jnp.zeros((vh, n_words), jnp.uint32) for _ in range(n_code)]
    for p in _rank_order(v):
        hit = q[:, p // v, p % v]
        first = hit & left
        left = left & ~hit
        code = [c | first if (p >> b) & 1 else c for b, c in enumerate(code)]
    has = ~left & row_mask(vw)
    # list the voxels that have a point, row-major: the i-th set bit of the words in order
    flat_has = has.reshape(-1)
    counts = jax.lax.population_count(flat_has).astype(jnp.int32)
    upto = jnp.cumsum(counts)  # set bits in words 0..n
    count = upto[-1]
    slot = jnp.arange(cfg.max_frontiers, dtype=jnp.int32)
    word = jnp.minimum(jnp.searchsorted(upto, slot, side="right"), flat_has.shape[0] - 1)  # holds the slot-th set bit
    bit = nth_set_bit(flat_has[word], slot - (upto[word] - counts[word]))
    inner = sum((((c.reshape(-1)[word] >> bit) & np.uint32(1)).astype(jnp.int32) << b) for b, c in enumerate(code))
    vy, vx = word // n_words, (word % n_words) * WORD + bit.astype(jnp.int32)
    iy, ix = jnp.divmod(inner, v)
    mask = slot < count
    cx = vx * v + ix - px
    cy = vy * v + iy - py
    cells = jnp.where(mask[:, None], jnp.stack([cx, cy], -1), 0).astype(jnp.int32)
    return Frontiers(cells=cells, mask=mask, count=count.astype(jnp.int32),
                     overflow=count > cfg.max_frontiers)


def frontiers(belief: jax.Array, start: jax.Array, cfg: EnvConfig) -> Frontiers:
    return downsample(frontier_cells(belief), start, cfg)
