"""Build the informative graph from a belief, every step, in fixed shapes.

Holds, per lattice slot: validity, the K = 25 neighbour table with line-of-sight edge
bits, utility, graph distance and predecessor from the robot's node, and the guidepost.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dare_jax.belief.bitrows import WORD, offset_phase_words, pack_bits, row_mask, shift_bits, unpack_bits
from dare_jax.belief.frontiers import frontiers as find_frontiers
from dare_jax.belief.types import Frontiers
from dare_jax.core.cells import FREE
from dare_jax.core.config import EnvConfig
from dare_jax.graph import lattice
from dare_jax.graph.utility import observed_counts
from dare_jax.graph.utility import utility as node_utility

INF = np.float32(1e9)  # a NumPy scalar: a jnp one would start the XLA backend at import


@struct.dataclass
class Graph:
    cells: jax.Array  # int32[N, 2] cell (x, y) of each lattice slot
    valid: jax.Array  # bool[N] node exists (free in belief, connected to the robot)
    edges: jax.Array  # bool[N, K] edge to neighbour slot k (self edge included)
    utility: jax.Array  # int32[N]
    dist: jax.Array  # float32[N] graph distance (m) from the robot's node; INF if unreachable
    pred: jax.Array  # int32[N] predecessor on a shortest path from the robot (-1 at root/none)
    guidepost: jax.Array  # bool[N]
    robot: jax.Array  # int32 robot's node slot
    frontiers: Frontiers


def los_words(belief: jax.Array, origin: jax.Array, cfg: EnvConfig) -> jax.Array:
    """Line of sight from every lattice node to each of its K neighbours, as bit rows:
    ``uint32[K, lattice_h, ceil(lattice_w / 32)]``, bit j of row i for node (i, j), whose
    cell is ``origin + node_cells * (j, i)`` (``origin`` = the start cell modulo
    ``node_cells``). A bit is set when every cell of the segment is free; cells off the map
    count as not free (a segment between two cells of the map never leaves it).

    The free map is repacked once a step so that, for any segment cell offset (dx, dy), the
    cells at that offset from all nodes of a lattice row are one static slice and a static
    shift of the packed words: no per-cell gather. ``lattice_w`` bits of a row cost one word
    up to 32 columns, the default map's 25 among them.
    """
    seg, seg_ok = lattice.edge_segments(cfg)
    k, lh, lw = cfg.node_cells, cfg.lattice_h, cfg.lattice_w
    s = -(-int(np.abs(seg[seg_ok]).max(initial=0)) // k)  # reach of a segment, in lattice steps
    pad = s * k
    # rows[Y, r] holds the cells (origin_x - pad + k J + r, origin_y - pad + Y) as bit J
    rows = offset_phase_words(belief == FREE, k, origin[0] - pad, origin[1] - pad, s,
                              k * (lh + 2 * s), lw + 2 * s + 1)
    n_out = rows.shape[-1]
    shifted = {}  # (column phase, word shift) -> all rows of that phase, shifted once

    def cells_at(cx, cy):  # the cell at offset (cx, cy) from every node, as bit rows [lh, words]
        r, a = (cx + pad) % k, (cx + pad) // k
        if (r, a) not in shifted:
            shifted[r, a] = shift_bits(rows[:, r], a)
        return shifted[r, a][cy + pad:cy + pad + k * lh:k]

    out = []
    for kk in range(seg.shape[0]):
        acc = None
        for cx, cy in seg[kk][seg_ok[kk]].tolist():
            acc = cells_at(cx, cy) if acc is None else acc & cells_at(cx, cy)
        out.append(jnp.full((lh, n_out), np.uint32(0xFFFFFFFF)) if acc is None else acc)
    return jnp.stack(out)[..., :-(-lw // WORD)] & row_mask(lw)


def edge_words(belief: jax.Array, origin: jax.Array, valid: jax.Array, cfg: EnvConfig) -> jax.Array:
    """Undirected edges as bit rows ``uint32[K, lattice_h, ceil(lattice_w / 32)]``: both ends
    valid and the line clear in either direction.

    (The authors set an edge when the node being updated sees its neighbour and never
    re-test it; since line of sight only ever turns clear, "clear either way" is what
    their graph converges to.)
    """
    kk, lh, lw = cfg.n_neighbours, cfg.lattice_h, cfg.lattice_w
    los = los_words(belief, origin, cfg)
    v = pack_bits(valid.reshape(lh, lw))  # [lh, words]
    r = cfg.neighbour_radius

    def at_neighbour(rows, dj, di):  # rows[i] bit j <- rows[i + di] bit j + dj (0 off the lattice)
        rows = jnp.pad(rows, ((r, r), (0, 0)))[r + di:r + di + lh]
        return shift_bits(rows, dj)

    out = []
    for k, (dj, di) in enumerate(lattice.neighbour_offsets(cfg).tolist()):
        rev = at_neighbour(los[kk - 1 - k], dj, di)
        out.append(v & at_neighbour(v, dj, di) & (los[k] | rev))
    return jnp.stack(out) & row_mask(lw)


def edge_table(belief: jax.Array, cells: jax.Array, valid: jax.Array, cfg: EnvConfig) -> jax.Array:
    """bool[N, K] undirected edges (``edge_words``) for lattice cells ``cells`` int32[N, 2]."""
    return _table_from_words(edge_words(belief, cells[0], valid, cfg), cfg)


def _table_from_words(words: jax.Array, cfg: EnvConfig) -> jax.Array:
    """Edge bit rows uint32[K, lh, words] -> bool[N, K], unpacked straight into node-major order
    (unpacking to [K, N] and transposing moved the whole table twice)."""
    j = np.arange(cfg.lattice_w)
    per_node = jnp.moveaxis(words, 0, -1)[:, j // WORD, :]  # [lh, lw, K]: the word holding column j
    bits = (per_node >> (j % WORD).astype(np.uint32)[None, :, None]) & np.uint32(1)
    return bits.astype(jnp.bool_).reshape(cfg.n_nodes, cfg.n_neighbours)


def _edge_planes(edges: jax.Array, cfg: EnvConfig) -> jax.Array:
    """edges bool[..., N, K] -> bool[..., K, lattice_h, lattice_w]: one lattice plane per neighbour slot."""
    planes = jnp.moveaxis(edges, -1, -2)
    return planes.reshape(planes.shape[:-1] + (cfg.lattice_h, cfg.lattice_w))


def _relax(dist: jax.Array, planes: jax.Array, cfg: EnvConfig, skip_self: bool = False):
    """One Bellman-Ford sweep on the lattice grid: ``(best, k)`` with ``best[..., i, j]`` the
    least ``dist[neighbour k] + length[k]`` over the node's edges (INF when none) and ``k``
    the first slot attaining it.

    A running minimum over the K shifted grids, which XLA fuses into one elementwise loop;
    gathering an [N, K] table and reducing it was 3x slower on the CPU.
    """
    r = cfg.neighbour_radius
    h, w = cfg.lattice_h, cfg.lattice_w
    pad = [(0, 0)] * (dist.ndim - 2) + [(r, r), (r, r)]
    g = jnp.pad(dist, pad, constant_values=INF)
    lengths = lattice.edge_lengths(cfg)
    best = jnp.full(dist.shape, INF)
    arg = jnp.full(dist.shape, cfg.n_neighbours, jnp.int32)
    for k, (dj, di) in enumerate(lattice.neighbour_offsets(cfg).tolist()):
        if skip_self and k == lattice.self_slot(cfg):
            continue
        cand = jnp.where(planes[..., k, :, :], g[..., r + di:r + di + h, r + dj:r + dj + w] + lengths[k], INF)
        better = cand < best  # strict: ties keep the first slot, as argmin does
        best = jnp.where(better, cand, best)
        arg = jnp.where(better, k, arg)
    return best, arg


def _bellman_ford(planes: jax.Array, dist0: jax.Array, cfg: EnvConfig) -> jax.Array:
    """Relax until no distance falls by more than 1e-4; returns the last sweep's distances.

    The loop carries the last two sweeps and tests them in its condition: a test in the body
    made XLA compute the sweep twice, once for the carry and once inside the reduction."""
    def sweep(dist):
        return jnp.minimum(dist, _relax(dist, planes, cfg)[0])

    def changed(carry):
        prev, dist = carry
        return (dist < prev - 1e-4).any()

    _, dist = jax.lax.while_loop(changed, lambda c: (c[1], sweep(c[1])), (dist0, sweep(dist0)))
    return dist


def shortest_paths(edges: jax.Array, source: jax.Array, cfg: EnvConfig, planes: jax.Array | None = None):
    """Bellman-Ford over the lattice edges: (dist float32[N] metres, pred int32[N]).
    ``planes`` (bool[K, lh, lw], the same edges by neighbour slot) saves a transpose when at hand."""
    nbr = jnp.asarray(lattice.neighbour_table(cfg)[0])
    n, shape = cfg.n_nodes, (cfg.lattice_h, cfg.lattice_w)
    planes = _edge_planes(edges, cfg) if planes is None else planes
    dist = _bellman_ford(planes, jnp.full(n, INF).at[source].set(0.0).reshape(shape), cfg)
    # predecessor: the neighbour through which the distance is attained (never the self edge)
    best, k = _relax(dist, planes, cfg, skip_self=True)
    dist, best, k = dist.reshape(n), best.reshape(n), k.reshape(n)
    has = (best <= dist + 1e-4) & (dist < INF) & (jnp.arange(n) != source)
    pred = jnp.where(has, nbr[jnp.arange(n), jnp.minimum(k, cfg.n_neighbours - 1)], -1).astype(jnp.int32)
    return dist, pred


def distances_from(edges: jax.Array, sources: jax.Array, cfg: EnvConfig) -> jax.Array:
    """Graph distances float32[S, N] from each of ``sources`` int32[S] (no predecessors)."""
    s = sources.shape[0]
    dist0 = jnp.full((s, cfg.n_nodes), INF).at[jnp.arange(s), sources].set(0.0)
    dist = _bellman_ford(_edge_planes(edges, cfg), dist0.reshape(s, cfg.lattice_h, cfg.lattice_w), cfg)
    return dist.reshape(s, cfg.n_nodes)


def path_mask(pred: jax.Array, target: jax.Array, cfg: EnvConfig) -> jax.Array:
    """bool[N]: nodes on the predecessor chain from ``target`` back to the root (target < 0: none)."""
    n = cfg.n_nodes

    def body(carry):
        node, mask, i = carry
        mask = mask.at[node].set(True)
        return pred[node], mask, i + 1

    _, mask, _ = jax.lax.while_loop(lambda c: (c[0] >= 0) & (c[2] < n), body,
                                    (target, jnp.zeros(n, jnp.bool_), jnp.int32(0)))
    return mask


def build_graph(belief: jax.Array, start: jax.Array, robot: jax.Array, visited: jax.Array,
                cfg: EnvConfig) -> Graph:
    """The informative graph of a belief with the robot at node slot ``robot``.

    Nodes are the lattice slots whose cell is free in the belief. With the documented sensor
    every free belief cell lies on a clear ray from a pose the robot reached, so the free
    belief is one 4-connected component holding the robot: "free and connected to the
    robot" equals "free" (checked by ``tests/test_graph.py``), and no flood fill is run.
    """
    cells, inb = lattice.node_cells(start, cfg)
    h, w = belief.shape
    valid = inb & (belief[jnp.clip(cells[:, 1], 0, h - 1), jnp.clip(cells[:, 0], 0, w - 1)] == FREE)
    words = edge_words(belief, cells[0], valid, cfg)
    edges = _table_from_words(words, cfg)
    fr = find_frontiers(belief, start, cfg)
    util = node_utility(observed_counts(belief, fr, start, valid, cfg), visited, cfg)
    dist, pred = shortest_paths(edges, robot, cfg, planes=unpack_bits(words, cfg.lattice_w))
    target = nearest_with_utility(dist, util)
    guide = path_mask(pred, target, cfg)
    return Graph(cells=cells, valid=valid, edges=edges, utility=util, dist=dist, pred=pred,
                 guidepost=guide, robot=robot.astype(jnp.int32), frontiers=fr)


def nearest_with_utility(dist: jax.Array, util: jax.Array) -> jax.Array:
    """Slot of the nearest reachable node with utility > 0, or -1 when there is none."""
    d = jnp.where((util > 0) & (dist < INF), dist, INF)
    k = jnp.argmin(d)
    return jnp.where(d[k] < INF, k, -1).astype(jnp.int32)
