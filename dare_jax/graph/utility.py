"""Node utility: observable frontier points per node (docs/semantics.md, "Frontiers and utility").

Work is per frontier point over a fixed stencil of nearby lattice nodes, never per node
over the whole map. A point at cell p sees a node at cell q when |p - q| < utility range
and the line from q to p (the authors check from the node) crosses no occupied and no
unknown belief cell (its end cell, the frontier point, is not tested).

The nodes within range of a point depend only on the point's position inside its
lattice cell (``node_cells`` x ``node_cells`` possibilities), so for each of those
sub-positions the in-range node offsets and their line-of-sight segments are tabulated
once in NumPy; the kernel then does one gather per (point, node, segment cell).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.belief.types import Frontiers
from dare_jax.core.cells import FREE
from dare_jax.core.config import EnvConfig
from dare_jax.core.lines import line_cells


@functools.lru_cache(maxsize=None)
def stencil_tables(cfg: EnvConfig):
    """Per sub-position s = ry * k + rx of a point inside its lattice cell:

    - ``node_off int32[S, P, 2]``: lattice offsets (dj, di) from the point's cell
      (floor((p - lattice origin) / k)) to the in-range nodes, padded to P;
    - ``pair_ok bool[S, P]``: slot holds a real in-range node;
    - ``seg int32[S, P, L, 2]``: cells tested, as offsets (dx, dy) from the node;
    - ``seg_ok bool[S, P, L]``.
    """
    k, rng = cfg.node_cells, cfg.utility_cells
    reach = rng // k + 2
    per = []
    for ry in range(k):
        for rx in range(k):
            pairs = []
            for di in range(-reach, reach + 1):
                for dj in range(-reach, reach + 1):
                    # point at (rx, ry) from its cell's node; node at (dj, di) lattice steps
                    dx = rx - dj * k  # point - node, cells
                    dy = ry - di * k
                    if dx * dx + dy * dy < rng * rng:
                        pairs.append((dj, di, line_cells(0, 0, dx, dy)[:-1]))
            per.append(pairs)
    p_max = max(len(p) for p in per)
    l_max = max(1, max(len(c) for p in per for _, _, c in p))
    s = k * k
    node_off = np.zeros((s, p_max, 2), np.int32)
    pair_ok = np.zeros((s, p_max), bool)
    seg = np.zeros((s, p_max, l_max, 2), np.int32)
    seg_ok = np.zeros((s, p_max, l_max), bool)
    for si, pairs in enumerate(per):
        for pi, (dj, di, cells) in enumerate(pairs):
            node_off[si, pi] = (dj, di)
            pair_ok[si, pi] = True
            if cells:
                seg[si, pi, : len(cells)] = cells
                seg_ok[si, pi, : len(cells)] = True
    return node_off, pair_ok, seg, seg_ok


def _flat_tables(cfg: EnvConfig, n_groups: int = 4):
    """Stencil tables as flat cell offsets, pairs sorted by segment length and split into
    groups whose padded length is the longest segment of the group (saves ~40% of the
    gathers against one padding for all)."""
    node_off, pair_ok, seg, seg_ok = stencil_tables(cfg)
    s, p, l, _ = seg.shape
    length = seg_ok.sum(-1)  # [S, P]
    order = np.argsort(length + (~pair_ok) * 10_000, axis=1, kind="stable")
    node_off = np.take_along_axis(node_off, order[..., None], 1)
    pair_ok = np.take_along_axis(pair_ok, order, 1)
    seg = np.take_along_axis(seg, order[..., None, None], 1)
    seg_ok = np.take_along_axis(seg_ok, order[..., None], 1)
    flat = np.where(seg_ok, seg[..., 1] * cfg.map_w + seg[..., 0], 0).astype(np.int32)
    bounds = np.linspace(0, p, n_groups + 1).round().astype(int)
    groups = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        lg = max(1, int(seg_ok[:, a:b].sum(-1).max()))
        groups.append((a, b, flat[:, a:b, :lg]))
    return node_off, pair_ok, groups


def _point_pairs(base: jax.Array, origin: jax.Array, cells: jax.Array, live: jax.Array,
                 node_valid: jax.Array, node_base: jax.Array, cfg: EnvConfig):
    """The stencil pairs of points ``cells`` int32[F, 2] (``live`` bool[F]), each with its own
    map: the map's belief cells sit in a flat vector from ``base[f]``, ``origin`` int32[F, 2] is
    its lattice origin (start % node_cells), its node validity sits in a flat vector from
    ``node_base[f]``. Returns ``(sub int32[F], node int32[F, P], ok bool[F, P],
    node_flat int32[F, P])``: the point's sub-position, each pair's node slot (of the point's
    own lattice), whether the pair is a real in-range valid node, and the flat index of the
    node's cell (add a segment's offsets from ``_flat_tables`` to get its cells)."""
    node_off, pair_ok, _ = _flat_tables(cfg)
    k = cfg.node_cells
    ox, oy = origin[:, 0], origin[:, 1]
    px = cells[:, 0] - ox
    py = cells[:, 1] - oy
    cj, rx = jnp.floor_divide(px, k), jnp.mod(px, k)
    ci, ry = jnp.floor_divide(py, k), jnp.mod(py, k)
    sub = ry * k + rx  # [F]
    off = jnp.asarray(node_off)[sub]  # [F, P, 2]
    nj = cj[:, None] + off[..., 0]
    ni = ci[:, None] + off[..., 1]
    on_lat = (nj >= 0) & (nj < cfg.lattice_w) & (ni >= 0) & (ni < cfg.lattice_h)
    node = jnp.where(on_lat, ni * cfg.lattice_w + nj, 0)
    ok = jnp.asarray(pair_ok)[sub] & on_lat & live[:, None] & node_valid[node_base[:, None] + node]
    node_flat = base[:, None] + (oy[:, None] + ni * k) * cfg.map_w + (ox[:, None] + nj * k)  # [F, P]
    return sub, node, ok, node_flat


def _clear(belief: jax.Array, idx: jax.Array, base: jax.Array, cfg: EnvConfig) -> jax.Array:
    """All cells ``idx`` [..., L] of the flat ``belief`` free (clipped to their map at flat
    ``base`` [..., 1]). Comparing the gathered cells, not the whole belief first, keeps the
    comparison in the gather (a boolean copy of thousands of maps cost a few percent of a step)."""
    return jnp.all(belief[jnp.clip(idx, base, base + cfg.map_h * cfg.map_w - 1)] == FREE, axis=-1)


@functools.lru_cache(maxsize=None)
def _padded_table(cfg: EnvConfig) -> np.ndarray:
    """The groups of ``_flat_tables`` side by side, each padded to the longest segment (a
    padded cell repeats the node's own cell, which is free for a valid node)."""
    _, _, groups = _flat_tables(cfg)
    l_max = max(flat.shape[-1] for _, _, flat in groups)
    return np.concatenate([np.pad(flat, ((0, 0), (0, 0), (0, l_max - flat.shape[-1]))) for _, _, flat in groups], 1)


def observations(belief: jax.Array, fr: Frontiers, start: jax.Array, node_valid: jax.Array,
                 cfg: EnvConfig) -> tuple[jax.Array, jax.Array]:
    """Which node observes which frontier point, as a sparse stencil: ``(node int32[F, P],
    sees bool[F, P])``: pair (f, p) says node ``node[f, p]`` sees point f when ``sees``.

    A segment lies in the bounding box of its two end cells, both in the map, so its
    cells need no bounds test; padded segment cells point at the node cell itself (free
    for a valid node), so the test is a plain "all free" over the gathered cells.
    """
    f = fr.cells.shape[0]
    zero = jnp.zeros(f, jnp.int32)
    origin = jnp.broadcast_to(start % cfg.node_cells, (f, 2))
    sub, node, ok, node_flat = _point_pairs(zero, origin, fr.cells, fr.mask, node_valid, zero, cfg)
    flat_belief = belief.reshape(-1)
    clear = [_clear(flat_belief, node_flat[:, a:b, None] + jnp.asarray(flat)[sub], zero[:, None, None], cfg)
             for a, b, flat in _flat_tables(cfg)[2]]
    return node, ok & jnp.concatenate(clear, axis=1)


def fold_observations(belief: jax.Array, fr: Frontiers, start: jax.Array, node_valid: jax.Array, cfg: EnvConfig,
                      fn, init, chunk: int = 32):
    """``fn(c, node, sees, acc) -> acc`` over the ``observations`` of chunks of ``chunk``
    points (chunk c holds points c * chunk ..; ``node, sees [chunk, P]``), from ``init``.

    Points are compacted at the front of the padded list, so the work runs over chunks only
    as far as the real count (under vmap: the batch's largest).
    """
    f = fr.cells.shape[0]
    n_chunks = -(-f // chunk)
    cells = jnp.pad(fr.cells, ((0, n_chunks * chunk - f), (0, 0)))
    mask = jnp.pad(fr.mask, (0, n_chunks * chunk - f))
    used = -(-jnp.minimum(fr.count, f) // chunk)

    def body(c, acc):
        part = Frontiers(cells=jax.lax.dynamic_slice_in_dim(cells, c * chunk, chunk),
                         mask=jax.lax.dynamic_slice_in_dim(mask, c * chunk, chunk),
                         count=fr.count, overflow=fr.overflow)
        node, sees = observations(belief, part, start, node_valid, cfg)
        return fn(c, node, sees, acc)

    return jax.lax.fori_loop(0, used, body, init)


def observed_counts(belief: jax.Array, fr: Frontiers, start: jax.Array, node_valid: jax.Array,
                    cfg: EnvConfig, chunk: int = 32) -> jax.Array:
    """int32[N]: number of frontier points each valid node observes.

    One map: the points in chunks of ``chunk`` up to the real count (``fold_observations``).
    Under ``jax.vmap`` the real points of all the batch's maps are listed together and
    taken in chunks up to their total (``_batched_counts``): a per-map loop would run every
    map to the batch's largest count, 2-3x the work at 64 to 4096 maps. Counts are sums of
    integers, so the order does not change them.
    """
    return _counts_fn(cfg, min(chunk, fr.cells.shape[0]))(belief, fr.cells, fr.mask, fr.count, start, node_valid)


@functools.lru_cache(maxsize=None)
def _counts_fn(cfg: EnvConfig, chunk: int):
    @jax.custom_batching.custom_vmap
    def counts(belief, cells, mask, count, start, node_valid):
        fr = Frontiers(cells=cells, mask=mask, count=count, overflow=count > cells.shape[0])

        def add(c, node, sees, acc):
            return acc.at[node.reshape(-1)].add(sees.reshape(-1).astype(jnp.int32))

        return fold_observations(belief, fr, start, node_valid, cfg, add, jnp.zeros(cfg.n_nodes, jnp.int32), chunk)

    @counts.def_vmap
    def _rule(axis_size, in_batched, *args):
        args = [a if b else jnp.broadcast_to(a, (axis_size,) + a.shape) for a, b in zip(args, in_batched)]
        return _batched_counts(*args, cfg=cfg, chunk=chunk), True

    return counts


def _compact(ok: jax.Array, size: int) -> jax.Array:
    """int32[size]: the flat indices of the True entries of ``ok`` bool[S, P], in order, then 0s:
    ``jnp.nonzero(ok.reshape(-1), size=size, fill_value=0)``. The ranks within a row come from
    a matrix product with a triangle of ones (exact in float32 for P < 2^24) and only the
    row totals go through a cumulative sum: XLA's CPU cumulative sum over all S x P entries
    took as long as the segment reads it saved."""
    s, p = ok.shape
    x = ok.astype(jnp.float32)
    within = (x @ jnp.asarray(np.triu(np.ones((p, p), np.float32)))).astype(jnp.int32)  # live pairs up to j
    rows = within[:, -1]
    before = jnp.cumsum(rows) - rows
    rank = jnp.where(ok, before[:, None] + within - 1, size)  # out of range: dropped
    flat = jnp.arange(s * p, dtype=jnp.int32).reshape(s, p)
    return jnp.zeros(size, jnp.int32).at[rank.reshape(-1)].set(flat.reshape(-1), mode="drop", unique_indices=True)


def _batched_counts(belief, cells, mask, count, start, node_valid, cfg: EnvConfig, chunk: int):
    """``observed_counts`` of a batch (leading axis B of every argument).

    The real points of all maps, map after map, are taken in chunks of ``chunk * B`` (at most
    4096: the loop's fixed cost is then small against its work). In a chunk, the pairs whose
    node is valid (about a quarter: the nodes around a frontier point are half unexplored)
    are listed (``_compact``) and only their segments read, all padded to the longest.
    """
    bsz, f = mask.shape
    n = jnp.minimum(count, f).astype(jnp.int32)  # real points of each map, at the front of its list
    ends = jnp.cumsum(n)
    total = ends[-1]
    size = int(min(max(chunk, min(chunk * bsz, 4096)), bsz * f))
    hw, nn = cfg.map_h * cfg.map_w, cfg.n_nodes
    flat_belief = belief.reshape(-1)
    valid = node_valid.reshape(-1)
    origin = start % cfg.node_cells
    table = jnp.asarray(_padded_table(cfg))  # [S, P, L]: one padding for all pairs

    def body(c, acc):
        g = c * size + jnp.arange(size, dtype=jnp.int32)
        env = jnp.minimum(jnp.searchsorted(ends, g, side="right"), bsz - 1).astype(jnp.int32)
        local = jnp.clip(g - (ends[env] - n[env]), 0, f - 1)
        sub, node, ok, node_flat = _point_pairs(env * hw, origin[env], cells[env, local], g < total,
                                                valid, env * nn, cfg)
        slot = (env[:, None] * nn + node).reshape(-1)
        live = ok.reshape(-1)
        n_live = live.sum()
        step = min(live.shape[0], 4096)
        pairs = _compact(ok, -(-live.shape[0] // step) * step)
        width = ok.shape[1]

        def part(m, acc):
            q = jax.lax.dynamic_slice_in_dim(pairs, m * step, step)
            pt = q // width
            idx = node_flat.reshape(-1)[q][:, None] + table[sub[pt], q % width]
            sees = _clear(flat_belief, idx, (env * hw)[pt][:, None], cfg) & (m * step + jnp.arange(step) < n_live)
            return acc.at[slot[q]].add(sees.astype(jnp.int32))

        return jax.lax.fori_loop(0, (n_live + step - 1) // step, part, acc)

    acc = jax.lax.fori_loop(0, (total + size - 1) // size, body, jnp.zeros(bsz * nn, jnp.int32))
    return acc.reshape(bsz, nn)


def utility(counts: jax.Array, visited: jax.Array, cfg: EnvConfig) -> jax.Array:
    """Counts <= min_utility become 0; visited nodes have utility 0."""
    return jnp.where((counts <= cfg.min_utility) | visited, 0, counts).astype(jnp.int32)
