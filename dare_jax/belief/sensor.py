"""Lidar belief update (docs/semantics.md, "Sensor and belief"), batched by ``jax.vmap``.

Every ray walks its precomputed line from the robot cell; it reveals ground-truth cells
in order, including the first occupied one, and stops there (or when it leaves the map).
The end cell of a ray is never revealed.

Everything happens in a fixed window around the robot, so every index is static:

* the ground truth is read into an S x S window centred on the robot (cells off the
  map read as occupied: a ray that leaves the map never re-enters it, so stopping it
  there changes nothing, and off-map cells are masked out of the result);
* each ray's cells are gathered from the window, and its first occupied cell says
  which cells it reaches;
* overlapping rays are merged without a scatter: cell c is revealed when any ray
  reaches it, and rays that reach c along the same cells share one answer, so each
  cell ORs over one representative per distinct path to it (1-7 of them, 18 k in all
  for 720 rays of 50 cells, against 46 k ray cells), grouped by that count;
* the window is dilated (3 x 3 footprint) and placed back into the map.

This replaced a scatter of all ray cells into the map and a cumsum along the rays (3x
faster on the CPU, same result: ``tests/test_env_parity.py``).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.core.cells import FREE, OCCUPIED
from dare_jax.core.config import EnvConfig
from dare_jax.core.lines import ray_table


@functools.lru_cache(maxsize=None)
def window_tables(n_rays: int, radius_cells: int, footprint: int, n_groups: int = 4):
    """Static tables of the windowed lidar (NumPy):

    - ``half``: window half-size (longest ray offset + footprint // 2), S = 2 half + 1;
    - ``ray_groups``: ``int32[n_g, L_g]`` per group of rays (sorted by length): the flat
      window index of each ray cell, padded with 0 past the ray's end;
    - ``reps``: per m, ``(ray int32[n_m, m], pos int32[n_m, m])``: for the cells reached along
      m distinct paths, one representative per path: its ray (in length order) and position;
    - ``slot int32[S * S]``: where each window cell's answer lies in the concatenated group
      results (the number of such cells, a False sentinel, when no ray reaches it).
    """
    off, ok = ray_table(n_rays, radius_cells)
    r_n, l_n, _ = off.shape
    half = int(np.abs(off[ok]).max()) + footprint // 2
    s = 2 * half + 1
    ray_idx = np.where(ok, (off[..., 1] + half) * s + (off[..., 0] + half), 0).astype(np.int32)
    node_of: dict[tuple[int, int], int] = {}  # (parent path, cell) -> path id
    reps: dict[int, list[int]] = {}  # cell -> one ray position per distinct path
    for r in range(r_n):
        parent = -1
        for i in range(l_n):
            if not ok[r, i]:
                break
            key = (parent, int(ray_idx[r, i]))
            if key not in node_of:
                node_of[key] = len(node_of)
                reps.setdefault(int(ray_idx[r, i]), []).append(r * l_n + i)
            parent = node_of[key]
    by_m: dict[int, list[int]] = {}
    for cell in sorted(reps):
        by_m.setdefault(len(reps[cell]), []).append(cell)
    groups, order = [], []
    for m in sorted(by_m):
        groups.append(np.array([reps[c] for c in by_m[m]], np.int32))
        order.extend(by_m[m])
    slot = np.full(s * s, len(order), np.int32)
    slot[np.array(order)] = np.arange(len(order))
    # rays sorted by length, in groups each padded to its longest ray (the first occupied cell
    # is a min-reduce over the padded positions: 10% fewer reads than one padding for all)
    length = ok.sum(1)
    by_length = np.argsort(length, kind="stable")
    rank = np.empty(r_n, np.int32)
    rank[by_length] = np.arange(r_n)
    bounds = np.linspace(0, r_n, n_groups + 1).round().astype(int)
    ray_groups = tuple(ray_idx[by_length[a:b], :max(1, int(length[by_length[a:b]].max()))]
                       for a, b in zip(bounds[:-1], bounds[1:]) if b > a)
    reps = tuple((rank[g // l_n], (g % l_n).astype(np.int32)) for g in groups)
    return half, ray_groups, reps, slot


def reveal_window(free_gt: jax.Array, robot_cell: jax.Array, cfg: EnvConfig) -> tuple[jax.Array, jax.Array]:
    """The cells the lidar sees from ``robot_cell`` (x, y) on ground truth ``free_gt``, in the
    S x S window centred on the robot (window cell (i, j) is map cell robot + (j, i) - half):
    ``(seen bool[S, S], free bool[S, S])``, both False off the map."""
    half, ray_groups, reps, slot = window_tables(cfg.n_rays, cfg.sensor_cells, cfg.sensor_footprint)
    s = 2 * half + 1
    h, w = free_gt.shape
    ys = robot_cell[1] - half + jnp.arange(s)
    xs = robot_cell[0] - half + jnp.arange(s)
    on_map = ((ys >= 0) & (ys < h))[:, None] & ((xs >= 0) & (xs < w))[None, :]
    window = free_gt[jnp.clip(ys, 0, h - 1)][:, jnp.clip(xs, 0, w - 1)] & on_map  # off map: occupied
    # A ray reaches the cells up to its first occupied one and stops there, revealing it;
    # positions past the ray's end read padding and only ever make ``first`` later than the
    # ray's last cell. The minimum is written out position by position (a cumsum or argmax
    # cost 2-4x the rest of the lidar; one min-reduction made XLA store every ray position
    # and reduce them in a second pass, the largest cost at thousands of environments).
    flat = window.reshape(-1)
    first = []
    for idx in ray_groups:
        lg = idx.shape[1]
        f = jnp.full(idx.shape[0], lg, jnp.int32)
        for i in range(lg - 1, -1, -1):  # from the far end: the last assignment is the nearest
            f = jnp.where(flat[jnp.asarray(idx[:, i])], f, i)
        first.append(f)
    first = jnp.concatenate(first)  # rays in length order
    merged = jnp.concatenate([(jnp.asarray(pos) <= first[jnp.asarray(ray)]).any(axis=1) for ray, pos in reps]
                             + [jnp.zeros(1, bool)])
    mask = merged[jnp.asarray(slot)].reshape(s, s) & on_map
    if cfg.sensor_footprint == 3:  # the authors' "3x3 aoe sensor to fix discretization error"
        m = jnp.pad(mask, 1)
        mask = functools.reduce(jnp.logical_or, [m[1 + dy:1 + dy + s, 1 + dx:1 + dx + s]
                                                 for dy in (-1, 0, 1) for dx in (-1, 0, 1)]) & on_map
    return mask, window


def _window_to_map(seen: jax.Array, robot_cell: jax.Array, shape: tuple[int, int]) -> jax.Array:
    """The robot-centred window ``seen`` placed in a map-sized mask (False elsewhere)."""
    half = (seen.shape[0] - 1) // 2
    h, w = shape
    # the window's top-left cell is robot - half, i.e. robot in a map padded by half
    canvas = jax.lax.dynamic_update_slice(jnp.zeros((h + 2 * half, w + 2 * half), jnp.bool_), seen,
                                          (robot_cell[1], robot_cell[0]))
    return canvas[half:half + h, half:half + w]


def sense(belief: jax.Array, free_gt: jax.Array, robot_cell: jax.Array, cfg: EnvConfig) -> jax.Array:
    """New belief int8[H, W] after one lidar sweep from ``robot_cell``.

    Only the window is read and written: the window is moved inside the map (clamped) and the
    sweep's cells shifted into it, so a step touches S x S cells of the belief instead of
    building a map-sized mask (at thousands of environments those map-sized passes were a
    sixth of the step). A map smaller than the window takes the map-sized mask."""
    seen, window = reveal_window(free_gt, robot_cell, cfg)
    n = seen.shape[0]
    half = (n - 1) // 2
    h, w = belief.shape
    if n > h or n > w:
        truth = jnp.where(free_gt, FREE, OCCUPIED).astype(belief.dtype)
        return jnp.where(_window_to_map(seen, robot_cell, (h, w)), truth, belief)
    y0 = jnp.clip(robot_cell[1] - half, 0, h - n)
    x0 = jnp.clip(robot_cell[0] - half, 0, w - n)
    # clamped window cell (i, j) is centred window cell (i, j) + (y0, x0) - (robot - half)
    dy = y0 - (robot_cell[1] - half) + half
    dx = x0 - (robot_cell[0] - half) + half
    pad = ((half, half), (half, half))
    seen = jax.lax.dynamic_slice(jnp.pad(seen, pad), (dy, dx), (n, n))
    free = jax.lax.dynamic_slice(jnp.pad(window, pad), (dy, dx), (n, n))
    old = jax.lax.dynamic_slice(belief, (y0, x0), (n, n))
    new = jnp.where(seen, jnp.where(free, FREE, OCCUPIED).astype(belief.dtype), old)
    return jax.lax.dynamic_update_slice(belief, new, (y0, x0))
