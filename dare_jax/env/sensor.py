"""Lidar belief update (SPEC "Belief and sensor"), batched by ``jax.vmap``.

Every ray walks its precomputed line from the robot cell; it reveals ground-truth cells
in order, including the first occupied one, and stops there (or when it leaves the map).
The end cell of a ray is never revealed. Overlapping rays are merged with a scatter-max
of a reveal mask, then the belief takes ground truth wherever the mask is set.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from dare_jax.config import EnvConfig
from dare_jax.env.lines import ray_table
from dare_jax.env.types import FREE, OCCUPIED


def reveal_mask(free_gt: jax.Array, robot_cell: jax.Array, cfg: EnvConfig) -> jax.Array:
    """bool[H, W]: cells the lidar sees from ``robot_cell`` (x, y) on ground truth ``free_gt``."""
    off, valid = ray_table(cfg.n_rays, cfg.sensor_cells)
    h, w = free_gt.shape
    xs = robot_cell[0] + jnp.asarray(off[..., 0])
    ys = robot_cell[1] + jnp.asarray(off[..., 1])
    inb = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h) & jnp.asarray(valid)
    occ = ~free_gt[jnp.clip(ys, 0, h - 1), jnp.clip(xs, 0, w - 1)]
    # A cell is reached when no earlier cell of its ray was occupied (the ray stops at the
    # first occupied cell, which it still reveals). Rays only move away from the robot,
    # so once a ray leaves the map it never re-enters: ``inb`` needs no prefix.
    occ_before = jnp.cumsum(occ, axis=1) - occ
    seen = inb & (occ_before == 0)
    flat = jnp.where(seen, ys * w + xs, h * w)  # out-of-range index -> dropped
    mask = jnp.zeros(h * w, jnp.bool_).at[flat.reshape(-1)].set(True, mode="drop").reshape(h, w)
    if cfg.sensor_footprint == 3:  # the authors' "3x3 aoe sensor to fix discretization error"
        m = jnp.pad(mask, 1)
        mask = functools.reduce(jnp.logical_or, [m[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
                                                 for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    return mask


def sense(belief: jax.Array, free_gt: jax.Array, robot_cell: jax.Array, cfg: EnvConfig) -> jax.Array:
    """New belief int8[H, W] after one lidar sweep from ``robot_cell``."""
    mask = reveal_mask(free_gt, robot_cell, cfg)
    truth = jnp.where(free_gt, FREE, OCCUPIED).astype(belief.dtype)
    return jnp.where(mask, truth, belief)
