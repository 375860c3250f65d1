"""The informative graph of an occupancy belief, vectorised NumPy (docs/semantics.md, "The informative graph", "Frontiers
and utility"; the same rules as ``dare_jax.graph``).

- Nodes: lattice points every ``node_cells`` cells from an anchor cell (the first pose),
  free in the belief and in the 8-connected free component of the robot's cell (found on
  row runs of free cells with a hook-and-compress union-find);
- edges: to the (2r+1)^2 lattice neighbours (self included) when the line is clear in
  either direction (4-connected Bresenham, end cell not tested, free cells only);
- frontiers: free cells with 2..7 unknown of their 8 neighbours, one per voxel of
  ``voxel_cells`` aligned to the anchor (the cell nearest the voxel's lower corner);
- utility: frontier points within ``utility_cells`` of a node with line of sight from the
  node; counts <= ``min_utility`` and visited nodes become 0;
- guidepost: the shortest path (Bellman-Ford over the edges, float32 as the JAX code)
  from the robot's node to the nearest node with utility.

Nodes are compacted: row c is the c-th valid lattice point in row-major order. Line-of-sight
tests are gathers over precomputed segment tables (flat cell offsets per map width).
Belief values: -1 unknown, 0 free, 1 occupied.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from dare_jax.core.actions import action_offsets
from dare_jax.core.cells import FREE, OCCUPIED, UNKNOWN  # noqa: F401
from dare_jax.core.features import node_features

INF = np.float32(1e9)


class OnboardError(ValueError):
    """Input the onboard planner cannot use; the message names the input and the problem."""


# the authors' 4-connected Bresenham walk, from the NumPy-only base
from dare_jax.core.lines import line_cells  # noqa: E402,F401

# ---- static tables ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class GraphSettings:
    node_cells: int  # lattice spacing in cells
    cell_size: float  # metres per cell (node features are in metres)
    utility_cells: float  # utility range in cells (a point counts when its distance is below)
    voxel_cells: int  # frontier down-sampling voxel in cells
    min_utility: int = 1
    neighbour_radius: int = 2
    max_frontiers: int | None = None  # keep at most this many points (voxel row-major), None: all

    def __post_init__(self):
        if self.node_cells < 1 or self.voxel_cells < 1 or self.utility_cells <= 0 or self.cell_size <= 0:
            raise OnboardError(f"graph settings must be positive: {self}")

    @property
    def n_neighbours(self) -> int:
        return (2 * self.neighbour_radius + 1) ** 2

    @property
    def self_slot(self) -> int:
        return self.n_neighbours // 2


class _Segments:
    """Cell offsets of many segments in one table: row s holds segment s's (dx, dy) offsets,
    padded with (0, 0), the segment's base cell (free wherever it is tested), to the longest
    segment's length in whole 8-cell words, so a row's test is an AND of 64-bit words. (Tables
    split by length class gather fewer cells, but their extra NumPy calls cost more than the
    cells they save at these sizes.)"""

    def __init__(self, segs: list[list[tuple[int, int]]]):
        self.width = -(-max((len(seg) for seg in segs), default=0) // 8) * 8
        self._dx = np.zeros((len(segs), self.width), np.int64)
        self._dy = np.zeros((len(segs), self.width), np.int64)
        for i, seg in enumerate(segs):
            if seg:
                self._dx[i, :len(seg)], self._dy[i, :len(seg)] = np.array(seg, np.int64).T
        self._flat: dict[tuple[int, type], np.ndarray] = {}

    def __len__(self) -> int:
        return self._dx.shape[0]

    def flat(self, w: int, dtype=np.int64) -> np.ndarray:
        """Flat cell offsets [segments, width] in a grid ``w`` cells wide (cached for the last width)."""
        key = (w, dtype)
        if key not in self._flat:
            self._flat = {key: (self._dy * w + self._dx).astype(dtype)}
        return self._flat[key]


@functools.lru_cache(maxsize=8)
def static_tables(s: GraphSettings):
    """Neighbour offsets, edge segments (and which slots are tested or mirrored), edge lengths
    (m), the utility stencil and the voxel rank for ``s`` (cached)."""
    r, k = s.neighbour_radius, s.node_cells
    off = action_offsets(np.arange(s.n_neighbours), r).astype(np.int64)  # (dj, di), the action codec's order
    # the segments leave out their first cell, the node itself (free), and their last, the end
    segs = [line_cells(0, 0, int(dj) * k, int(di) * k)[1:-1] for dj, di in off]
    edge_segs = _Segments(segs)
    # a slot whose segment is the opposite slot's seen from the neighbour (the same cells: a
    # symmetric line) reads that one's result; the other slots and the self slot are tested
    kk = off.shape[0]
    mirrored = np.array([o < kk - 1 - o and
                         sorted(map(tuple, segs[o])) == sorted((x + int(dj) * k, y + int(di) * k)
                                                               for x, y in segs[kk - 1 - o])
                         for o, (dj, di) in enumerate(off)])
    edge_slots = {"tested": np.flatnonzero(~mirrored), "mirrored": np.flatnonzero(mirrored)}
    length_m = (np.sqrt((off.astype(np.float64) ** 2).sum(-1)) * k * s.cell_size).astype(np.float32)
    # utility stencil per sub-position (rx, ry) of a point inside its lattice cell: the in-range
    # nodes (dj, di) from the point's lattice cell, and the tested cells relative to the point
    rng2 = float(s.utility_cells) ** 2
    reach = int(math.ceil(s.utility_cells / k)) + 1
    pair_dj, pair_di, segs, first, count = [], [], [], [], []
    for ry in range(k):
        for rx in range(k):
            first.append(len(pair_dj))
            for di in range(-reach, reach + 1):
                for dj in range(-reach, reach + 1):
                    dx, dy = rx - dj * k, ry - di * k  # point - node, cells
                    if dx * dx + dy * dy < rng2:
                        pair_dj.append(dj)
                        pair_di.append(di)
                        segs.append([(cx - dx, cy - dy) for cx, cy in line_cells(0, 0, dx, dy)[1:-1]])
            count.append(len(pair_dj) - first[-1])
    util = {"dj": np.array(pair_dj, np.int64), "di": np.array(pair_di, np.int64), "segs": _Segments(segs),
            "first": np.array(first, np.int64), "count": np.array(count, np.int64), "reach": reach}
    rank = _inner_rank(s.voxel_cells)
    return off, (edge_segs, edge_slots), length_m, util, rank


def _inner_rank(v: int) -> np.ndarray:
    """Rank of each in-voxel offset (iy * v + ix) by distance to the lower corner, then row-major."""
    iy, ix = np.divmod(np.arange(v * v), v)
    order = np.lexsort((np.arange(v * v), ix ** 2 + iy ** 2))
    rank = np.empty(v * v, np.int64)
    rank[order] = np.arange(v * v)
    return rank


def _expand(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For groups of ``counts`` items: (group of each item, index of the item inside its group)."""
    total = int(counts.sum())
    group = np.repeat(np.arange(counts.shape[0]), counts)
    within = np.arange(total) - np.repeat(np.cumsum(counts) - counts, counts)
    return group, within


def _clear(free_flat: np.ndarray, base: np.ndarray, seg: np.ndarray, table: _Segments, w: int) -> np.ndarray:
    """bool[m]: every cell of segment ``seg[i]`` (offsets from the free flat cell ``base[i]``)
    is free: one gather of the table's rows (the padding tests the base cell). Cell indices
    are int32 where the grid allows (half the bytes to move)."""
    dtype = np.int32 if free_flat.shape[0] < 2 ** 31 else np.int64
    cells = table.flat(w, dtype)[seg]
    cells += base.astype(dtype)[:, None]
    return _rows_all(np.take(free_flat, cells, mode="clip"))


_ALL_BYTES = np.uint64(0x0101010101010101)  # eight True bytes


def _rows_all(b: np.ndarray) -> np.ndarray:
    """``b.all(1)`` of a C-contiguous bool [m, 8 q]: an AND of its q 64-bit words per row (NumPy's
    ``all`` over a short last axis is several times slower)."""
    words = b.view(np.uint64)
    if words.shape[1] == 0:
        return np.ones(b.shape[0], bool)
    acc = words[:, 0].copy()
    for j in range(1, words.shape[1]):
        acc &= words[:, j]
    return acc == _ALL_BYTES


# ---- connectivity ----------------------------------------------------------------------------

def free_runs(free: np.ndarray):
    """Maximal horizontal runs of free cells: (row, first col, last col), row-major."""
    h, w = free.shape
    pad = np.zeros((h, w + 2), bool)
    pad[:, 1:-1] = free
    # the [h, w + 1] steps between padded columns change at a run's start and after its end:
    # their flat indices alternate start, end (row-major, a row's runs close inside the row)
    steps = np.flatnonzero(np.not_equal(pad[:, 1:], pad[:, :-1]))
    rows, c0 = np.divmod(steps[0::2], w + 1)
    return rows, c0, steps[1::2] % (w + 1) - 1


def run_labels(rows: np.ndarray, c0: np.ndarray, c1: np.ndarray, w: int) -> np.ndarray:
    """Component label (smallest run index) of every run, 8-connectivity."""
    n = rows.shape[0]
    lab = np.arange(n)
    if n == 0:
        return lab
    b = w + 2
    start_key = rows * b + c0
    end_key = rows * b + c1
    lo = np.searchsorted(end_key, (rows + 1) * b + c0 - 1, "left")
    hi = np.searchsorted(start_key, (rows + 1) * b + c1 + 1, "right")
    cnt = np.maximum(hi - lo, 0)
    ea, within = _expand(cnt)
    eb = lo[ea] + within
    while ea.shape[0]:
        la, lb = lab[ea], lab[eb]
        diff = np.flatnonzero(la != lb)
        if diff.shape[0] == 0:
            break
        ea, eb, la, lb = ea[diff], eb[diff], la[diff], lb[diff]
        np.minimum.at(lab, np.maximum(la, lb), np.minimum(la, lb))
        while True:  # pointer jumping until every run points at its root
            nxt = lab[lab]
            if not np.not_equal(nxt, lab).any():
                break
            lab = nxt
    return lab


# ---- the graph -------------------------------------------------------------------------------

@dataclasses.dataclass
class Graph:
    """One frame's graph, nodes compacted in row-major lattice order."""

    ij: np.ndarray  # int64[n, 2] lattice (i, j) relative to the anchor (row, column), may be < 0
    cells: np.ndarray  # int64[n, 2] grid cell (x, y)
    nbr: np.ndarray  # int64[n, K] row of lattice neighbour k, n where it is not a node
    edge: np.ndarray  # bool[n, K]
    counts: np.ndarray  # int64[n] frontier points observed
    utility: np.ndarray  # int64[n]
    dist: np.ndarray  # float32[n] graph distance (m) from the robot's node, INF when unreachable
    pred: np.ndarray  # int64[n] predecessor on a shortest path, -1 at the robot / none
    guidepost: np.ndarray  # bool[n]
    robot: int  # row of the robot's node
    target: int  # row of the nearest node with utility, -1 when none
    frontiers: np.ndarray  # int64[F, 2] down-sampled frontier points (x, y)
    n_frontiers: int  # before truncation to max_frontiers
    features: np.ndarray  # float32[n, 5] DARE node features
    offsets: np.ndarray  # int64[K, 2] lattice offsets (dj, di) of the neighbour slots

    @property
    def n(self) -> int:
        return self.ij.shape[0]

    @property
    def done(self) -> bool:
        """Exploration complete: no node has utility."""
        return int(self.utility.sum()) == 0


def build_graph(belief: np.ndarray, anchor_cell, robot_cell, visited, s: GraphSettings,
                visit_robot: bool = True) -> Graph:
    """The graph of ``belief`` int8[H, W] (-1/0/1, [y, x]) on the lattice through
    ``anchor_cell`` (x, y; may lie outside the grid) with the robot at the free cell
    ``robot_cell``; its node is the node nearest that cell. ``visited``: lattice (i, j)
    the robot has been at (``visit_robot``: its current node counts as visited)."""
    h, w = belief.shape
    k = s.node_cells
    off, (edge_segs, edge_slots), length_m, util_t, rank = static_tables(s)
    kk = off.shape[0]
    ax, ay = int(anchor_cell[0]), int(anchor_cell[1])
    rx, ry = int(robot_cell[0]), int(robot_cell[1])
    free = belief == FREE
    if not free[ry, rx]:
        raise OnboardError(f"the robot's cell ({rx}, {ry}) is not free")
    free_flat = free.reshape(-1)

    # lattice points inside the grid: x = ox + k * jl, y = oy + k * il
    ox, oy = ax % k, ay % k
    j0, i0 = (ox - ax) // k, (oy - ay) // k  # lattice (j, i) of local (0, 0)
    lw, lh = (w - 1 - ox) // k + 1, (h - 1 - oy) // k + 1
    if lw <= 0 or lh <= 0:
        raise OnboardError("no lattice point lies inside the grid")
    lat_free = free[oy::k, ox::k][:lh, :lw]

    # the robot's 8-connected free component, tested at the lattice points
    rows, c0, c1 = free_runs(free)
    lab = run_labels(rows, c0, c1, w)
    b = w + 2
    start_key = rows * b + c0
    il_f, jl_f = np.nonzero(lat_free)
    cx, cy = ox + k * jl_f, oy + k * il_f
    run = np.searchsorted(start_key, cy * b + cx, "right") - 1
    robot_run = np.searchsorted(start_key, ry * b + rx, "right") - 1
    conn = lab[run] == lab[robot_run]
    il, jl = il_f[conn], jl_f[conn]
    n = il.shape[0]
    cells = np.empty((n, 2), np.int64)
    np.multiply(jl, k, out=cells[:, 0])
    cells[:, 0] += ox
    np.multiply(il, k, out=cells[:, 1])
    cells[:, 1] += oy
    if n == 0:
        raise OnboardError(f"no lattice node lies in the free space connected to the robot's cell ({rx}, {ry}) "
                           f"(node spacing {k} cells)")
    row_of = np.full((lh, lw), -1, np.int64)
    row_of[il, jl] = np.arange(n)

    # neighbour table (compact rows) and line-of-sight edges
    # row_of with a border of -1 wide enough for the neighbour slots and the utility stencil
    pad = max(s.neighbour_radius, util_t["reach"] + 1)
    wide = lw + 2 * pad
    padded = np.full((lh + 2 * pad, wide), -1, np.int64)
    padded[pad:pad + lh, pad:pad + lw] = row_of
    nbr = np.take(padded, ((il + pad) * wide + jl + pad)[:, None] + (off[:, 1] * wide + off[:, 0])[None, :])
    has = nbr >= 0
    nbr = np.where(has, nbr, n)
    node_flat = cells[:, 1] * w + cells[:, 0]
    tested, mirrored = edge_slots["tested"], edge_slots["mirrored"]
    pa, pj = np.nonzero(has[:, tested])
    pk = tested[pj]
    los = np.zeros((n + 1, kk), bool)
    los[pa, pk] = _clear(free_flat, node_flat[pa], pk, edge_segs, w)
    # the neighbour's test of the same cells; then either direction's (flat [n + 1, K] reads)
    los[:n, mirrored] = np.take(los, nbr[:, mirrored] * kk + ((kk - 1) - mirrored))
    edge = np.take(los, nbr * kk + np.arange(kk - 1, -1, -1))
    edge |= los[:n]
    edge &= has

    # frontiers, down-sampled per voxel aligned to the anchor
    unknown = np.zeros((h + 2, w + 2), np.uint8)
    np.equal(belief, UNKNOWN, out=unknown[1:-1, 1:-1].view(bool))
    row3 = unknown[:, :-2] + unknown[:, 1:-1]  # 3 x 3 box sums, separably
    row3 += unknown[:, 2:]
    cnt = row3[:-2] + row3[1:-1]
    cnt += row3[2:]
    cnt -= unknown[1:-1, 1:-1]  # the 8 neighbours' unknown count
    cnt -= 2
    is_frontier = cnt <= 5  # 2..7 (uint8: below 2 wraps to the top)
    is_frontier &= free
    fy, fx = np.divmod(np.flatnonzero(is_frontier), w)
    v = s.voxel_cells
    vx, ix = np.divmod(fx - ax, v)
    vy, iy = np.divmod(fy - ay, v)
    if fx.shape[0]:
        # voxels row-major from the grid's first voxel row and column (bounds from the anchor)
        vx0, vy0 = (-ax) // v, (-ay) // v
        vkey = (vy - vy0) * ((w - 1 - ax) // v - vx0 + 1) + (vx - vx0)
        order = np.lexsort((rank[iy * v + ix], vkey))
        sk = vkey[order]
        first = np.empty(sk.shape[0], bool)
        first[0] = True
        np.not_equal(sk[1:], sk[:-1], out=first[1:])
        firsts = order[first]
    else:
        firsts = np.zeros(0, np.int64)
    n_frontiers = firsts.shape[0]
    if s.max_frontiers is not None:
        firsts = firsts[: s.max_frontiers]
    frontiers = np.empty((firsts.shape[0], 2), np.int64)
    px, py = np.take(fx, firsts, out=frontiers[:, 0]), np.take(fy, firsts, out=frontiers[:, 1])

    # utility: frontier points each node sees
    counts = np.zeros(n, np.int64)
    if px.shape[0]:
        cj, rxp = np.divmod(px - ox, k)
        ci, ryp = np.divmod(py - oy, k)
        sub = ryp * k + rxp
        pt, within = _expand(util_t["count"][sub])
        pair = util_t["first"][sub][pt] + within
        # the pair's node in the padded row_of (its point's lattice cell is -1 .. lw - 1, lh - 1)
        node = padded.reshape(-1)[((ci + pad) * wide + cj + pad)[pt] + (util_t["di"] * wide + util_t["dj"])[pair]]
        ok = np.flatnonzero(node >= 0)
        pt, pair, node = pt[ok], pair[ok], node[ok]
        seen = _clear(free_flat, (py * w + px)[pt], pair, util_t["segs"], w)
        counts = np.bincount(node[seen], minlength=n).astype(np.int64)
    ij = np.empty((n, 2), np.int64)
    np.add(il, i0, out=ij[:, 0])
    np.add(jl, j0, out=ij[:, 1])
    robot = int(np.argmin((cells[:, 0] - rx) ** 2 + (cells[:, 1] - ry) ** 2))
    vis = np.zeros(n, bool)
    vis[robot] = visit_robot
    if visited:
        vis_ij = np.array(list(visited), np.int64).reshape(-1, 2) - [i0, j0]
        inside = (vis_ij[:, 0] >= 0) & (vis_ij[:, 0] < lh) & (vis_ij[:, 1] >= 0) & (vis_ij[:, 1] < lw)
        vrow = row_of[vis_ij[inside, 0], vis_ij[inside, 1]]
        vis[vrow[vrow >= 0]] = True
    utility = np.where((counts <= s.min_utility) | vis, 0, counts)

    dist, pred = shortest_paths(edge, nbr, length_m, robot, s.self_slot)
    d = np.where((utility > 0) & (dist < INF), dist, INF)
    target = int(np.argmin(d))
    target = target if d[target] < INF else -1
    guide = np.zeros(n, bool)
    node_i = target
    while node_i >= 0 and not guide[node_i]:
        guide[node_i] = True
        node_i = int(pred[node_i])

    feats = node_features(cells - cells[robot], utility, guide, robot, s.cell_size)
    return Graph(ij=ij, cells=cells, nbr=nbr, edge=edge, counts=counts, utility=utility, dist=dist, pred=pred,
                 guidepost=guide, robot=robot, target=target, frontiers=frontiers,
                 n_frontiers=n_frontiers, features=feats, offsets=off)


def shortest_paths(edge: np.ndarray, nbr: np.ndarray, length_m: np.ndarray, source: int, self_slot: int):
    """Bellman-Ford in float32 (as ``dare_jax.graph.graph.shortest_paths``): (dist, pred).
    Slot-major [K, n] so each sweep's minimum runs over a leading axis; the self slot (length
    0) keeps every distance, so a sweep's minimum never exceeds the last."""
    n = edge.shape[0]
    nbr_t = np.ascontiguousarray(nbr.T)
    step = np.where(edge.T, length_m[:, None], INF).astype(np.float32)  # [K, n]
    step[self_slot] = 0.0
    dist = np.full(n + 1, INF, np.float32)
    dist[source] = 0.0
    tol = np.float32(1e-4)
    head, lim, improved = dist[:n], np.empty(n, np.float32), np.empty(n, bool)  # (buffers: a sweep is a few small calls)
    while True:
        cand = dist[nbr_t]
        cand += step
        new = np.minimum.reduce(cand, axis=0)
        np.subtract(head, tol, out=lim)
        np.less(new, lim, out=improved)
        head[...] = new
        if not improved.any():
            break
    cand = dist[nbr_t]
    cand += step
    cand[self_slot] = INF
    kbest = np.argmin(cand, axis=0)
    cols = np.arange(n)
    best = cand[kbest, cols]
    dist = dist[:n].copy()
    has = (best <= dist + tol) & (dist < INF)
    has[source] = False
    pred = np.where(has, nbr_t[kbest, cols], -1)
    return dist, pred
