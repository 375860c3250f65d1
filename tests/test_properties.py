"""Property tests (hypothesis) on the small 40 m world (``tests/helpers.TINY``).

(a) The map generator: for any seed, the promises of ``dare_jax.maps.generator``: a walled
    outer ring of blocks, one connected free space, a free and encodable start cell in a free
    start room, the free fraction inside the generator's bounds, block-sized rooms, and the
    cells are exactly the rendered block layout (and load back from a DARE image).
(b) The informative graph (``dare_jax.graph``) on random beliefs: sensor sweeps along random
    episodes on generated maps, and random patches of unknown / free / occupied cells. Nodes,
    edges, frontier points, utility, shortest paths, the guidepost, the DARE observation and
    the corpus record must obey the rules of docs/semantics.md, "The informative graph" / "Frontiers and utility".
(c) Parity: the onboard NumPy graph (``dare_jax.onboard.graph``) equals the JAX graph on the
    same random beliefs, node for node.

Every array shape is the same in all examples (one 100 x 100 map, one lattice, one frontier
padding), so each jitted function compiles once; hypothesis varies only values. Runs are
deterministic (``derandomize``) and write no example database.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from scipy import ndimage

from dare_jax.core.features import lattice_node_features as node_features
from dare_jax.core.lines import line_cells
from dare_jax.belief.sensor import sense
from dare_jax.graph import lattice
from dare_jax.graph.graph import build_graph
from dare_jax.graph.observation import AUTHORS_PAD, observe, to_authors_layout
from dare_jax.core.cells import POS_SCALE_M, UTILITY_SCALE
from dare_jax.maps import generator as gen
from dare_jax.maps.io import START_INDEX, preprocess_image, render_image
from dare_jax.onboard import graph as onboard
from tests.helpers import TINY

UNKNOWN, FREE, OCCUPIED = -1, 0, 1
CFG = TINY
H, W = CFG.map_h, CFG.map_w
N, K = CFG.n_nodes, CFG.n_neighbours
KC = CFG.node_cells  # lattice spacing in cells
SELF = lattice.self_slot(CFG)
NBR, INSIDE = lattice.neighbour_table(CFG)
LENGTHS = lattice.edge_lengths(CFG)
UNREACHABLE = 1e8  # the JAX graph marks unreachable nodes with dist 1e9
EIGHT = np.ones((3, 3), bool)


def props(n: int):
    """Deterministic hypothesis settings with ``n`` examples (no deadline: the first example
    of a test may include a compile)."""
    return settings(max_examples=n, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


# ---- jitted kernels (fixed shapes: one compile each) ------------------------------------------

_sense = jax.jit(functools.partial(sense, cfg=CFG))
_graph = jax.jit(functools.partial(build_graph, cfg=CFG))
_observe = jax.jit(functools.partial(observe, cfg=CFG))
_authors = jax.jit(to_authors_layout)
_image = jax.jit(functools.partial(gen.layout_to_image, cfg=CFG))


@functools.lru_cache(maxsize=256)
def generated(seed: int):
    """(blocks, start block (bx, by), free [H, W], start (x, y)) of the generated map of ``seed``."""
    # called as generate_map calls them, so that it reuses these compiled functions
    blocks, start_block = gen.generate_layout(jax.random.PRNGKey(seed), CFG, gen.DEFAULT_PARAMS)
    free, start = gen.layout_to_map(blocks, start_block, CFG)
    return tuple(np.asarray(a) for a in (blocks, start_block, free, start))


def graph_of(belief, start, robot, visited):
    """The JAX graph as NumPy arrays."""
    g = _graph(jnp.asarray(belief, jnp.int8), jnp.asarray(start, jnp.int32), jnp.int32(robot),
               jnp.asarray(visited, bool))
    return jax.tree_util.tree_map(np.asarray, g)


def lattice_cells(start):
    """Cell (x, y) of every lattice slot and whether it is on the map (independent of the library)."""
    i, j = np.divmod(np.arange(N), CFG.lattice_w)
    x, y = start[0] % KC + KC * j, start[1] % KC + KC * i
    return np.stack([x, y], -1), (x < W) & (y < H)


def slot_of_cell(cell, start) -> int:
    return int((cell[1] // KC) * CFG.lattice_w + cell[0] // KC)


def free_nodes(belief, start) -> np.ndarray:
    cells, inb = lattice_cells(start)
    return np.flatnonzero(inb & (belief[np.minimum(cells[:, 1], H - 1), np.minimum(cells[:, 0], W - 1)] == FREE))


@functools.lru_cache(maxsize=None)
def _offsets(dx: int, dy: int) -> np.ndarray:
    """Cells tested on a line of sight from (0, 0) to (dx, dy): every cell but the end cell."""
    return np.array(line_cells(0, 0, dx, dy)[:-1], np.int64).reshape(-1, 2)


def clear(free, a, b) -> bool:
    """Line of sight from cell a to cell b: all cells of the walk but b are free."""
    off = _offsets(int(b[0] - a[0]), int(b[1] - a[1]))
    return bool(free[a[1] + off[:, 1], a[0] + off[:, 0]].all())


def frontier_mask(belief) -> np.ndarray:
    """Free cells with 2..7 unknown of their 8 neighbours (off the map is not unknown)."""
    unk = np.pad(belief == UNKNOWN, 1).astype(np.int32)
    n = sum(unk[1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
            for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dx, dy) != (0, 0))
    return (belief == FREE) & (n >= 2) & (n <= 7)


# ---- strategies ---------------------------------------------------------------------------------

seeds = st.integers(0, 2**31 - 1)
picks = st.integers(0, 2**16)  # an index into a list drawn later, taken modulo its length


def sweep_belief(free, start, sweeps):
    """Belief after a sweep at the start and one from each of ``sweeps`` (indices into the free
    belief cells at the time, row-major): the robot senses only where the belief is free."""
    b = _sense(jnp.full((H, W), UNKNOWN, jnp.int8), jnp.asarray(free), jnp.asarray(start, jnp.int32))
    for p in sweeps:
        ys, xs = np.nonzero(np.asarray(b) == FREE)
        i = p % ys.shape[0]
        b = _sense(b, jnp.asarray(free), jnp.asarray([xs[i], ys[i]], jnp.int32))
    return np.asarray(b)


@st.composite
def sweep_cases(draw):
    """(belief, start, robot slot, visited bool[N], free ground truth) from random sweeps on a
    generated map, with the robot at a random free node and a random visited set."""
    _, _, free, start = generated(draw(seeds))
    belief = sweep_belief(free, start, draw(st.lists(picks, max_size=5)))
    return (belief, start, *robot_and_visited(draw, belief, start), free)


def robot_and_visited(draw, belief, start):
    """A random free node for the robot and a random set of free nodes, with it, visited."""
    nodes = free_nodes(belief, start)
    robot = int(nodes[draw(picks) % nodes.shape[0]])
    visited = np.zeros(N, bool)
    visited[[int(nodes[p % nodes.shape[0]]) for p in draw(st.lists(picks, max_size=12))]] = True
    visited[robot] = True
    return robot, visited


@st.composite
def patch_cases(draw, connected: bool = True):
    """(belief, start, robot slot, visited) of a random belief: a background, a free rectangle
    around a random start cell, up to 10 rectangles of unknown / free / occupied, and
    salt-and-pepper cells. With ``connected`` free cells outside the start cell's 8-connected
    free component are turned unknown or occupied (as in any belief a robot can build, the
    free space is one piece)."""
    value = st.sampled_from([UNKNOWN, FREE, OCCUPIED])
    b = np.full((H, W), draw(value), np.int8)
    start = np.array([draw(st.integers(0, W - 1)), draw(st.integers(0, H - 1))], np.int32)
    rw, rh = draw(st.integers(0, 40)), draw(st.integers(0, 40))
    b[max(0, start[1] - rh):start[1] + rh + 1, max(0, start[0] - rw):start[0] + rw + 1] = FREE
    rects = draw(st.lists(st.tuples(st.integers(0, W - 1), st.integers(0, H - 1), st.integers(1, 60),
                                    st.integers(1, 60), value), max_size=10))
    for x, y, w, h, v in rects:
        b[y:y + h, x:x + w] = v
    density = draw(st.sampled_from([0.0, 0.01, 0.05, 0.2]))
    rng = np.random.default_rng(draw(picks))
    spots = rng.random((H, W)) < density
    b[spots] = rng.choice(np.array([UNKNOWN, FREE, OCCUPIED], np.int8), size=int(spots.sum()))
    b[start[1], start[0]] = FREE
    if connected:
        lab, _ = ndimage.label(b == FREE, structure=EIGHT)
        b[(b == FREE) & (lab != lab[start[1], start[0]])] = draw(st.sampled_from([UNKNOWN, OCCUPIED]))
    return (b, start, *robot_and_visited(draw, b, start))


def speckled_case():
    """All free but the cells with even x and y, unknown: nearly every free cell is a frontier
    cell, far more voxels than the frontier padding (overflow), and few lines of sight."""
    b = np.zeros((H, W), np.int8)
    b[::2, ::2] = UNKNOWN
    start = np.array([11, 21], np.int32)
    visited = np.zeros(N, bool)
    robot = slot_of_cell(start, start)
    visited[[robot, robot + 1]] = True
    return b, start, robot, visited


# ---- (a) the map generator ---------------------------------------------------------------------

@props(25)
@given(seeds)
def test_generated_map_walls_start_and_free_fraction(seed):
    """Any seed gives a bool[H, W] map whose outer ring of 5 m blocks is wall, whose start cell
    is free with the 10 cells to its left free (a DARE image can encode it), inside a free
    3 x 3-block start room, and whose free fraction lies in [min_free, max_free]."""
    blocks, start_block, free, start = generated(seed)
    assert free.shape == (H, W) and free.dtype == bool
    assert start.shape == (2,) and start.dtype == np.int32
    geo = gen.block_geometry(CFG)
    assert blocks.shape == (geo.blocks_h, geo.blocks_w) and blocks.dtype == bool
    assert not blocks[0].any() and not blocks[-1].any() and not blocks[:, 0].any() and not blocks[:, -1].any()
    edge = int(geo.rows_whole[0])  # whole cells of the wall ring's blocks
    assert not free[:edge].any() and not free[-edge:].any()
    assert not free[:, :edge].any() and not free[:, -edge:].any()
    x, y = int(start[0]), int(start[1])
    assert free[y, x - START_INDEX:x + 1].all()
    bx, by = int(start_block[0]), int(start_block[1])
    assert blocks[by, bx]
    side = gen.DEFAULT_PARAMS.start_room
    rooms = ndimage.binary_erosion(blocks, structure=np.ones((side, side)), border_value=0)
    room_of_start = ndimage.binary_dilation(rooms, structure=np.ones((side, side)))
    assert room_of_start[by, bx], "the start block is in no free 3 x 3-block room"
    lo = np.ceil(gen.DEFAULT_PARAMS.min_free * H * W)
    hi = np.floor(gen.DEFAULT_PARAMS.max_free * H * W)
    assert lo <= free.sum() <= hi


@props(25)
@given(seeds)
def test_generated_free_space_is_one_block_sized_component(seed):
    """All free space is one connected component (4- and 8-connected, cells and blocks), and
    free cells come in block-sized pieces: every free cell lies in a free 12 x 12 window."""
    blocks, _, free, _ = generated(seed)
    assert ndimage.label(blocks)[1] == 1
    assert ndimage.label(free)[1] == 1
    assert ndimage.label(free, structure=EIGHT)[1] == 1
    w = int(gen.block_geometry(CFG).rows_whole.min())
    core = ndimage.binary_erosion(free, structure=np.ones((w, w)), border_value=0)
    assert not (free & ~ndimage.binary_dilation(core, structure=np.ones((w, w)))).any()


@props(20)
@given(seeds)
def test_generated_map_is_the_rendered_layout(seed):
    """The map is what the loader reads from the layout's DARE image (blocks of 25 px, 127 wall,
    195 free, start block 208; 2 x 2 min-pooling): the same free cells and start cell, the
    start is the start block's start cell, the map survives a DARE-image round trip, and the
    same seed gives the same map."""
    blocks, start_block, free, start = generated(seed)
    img = np.asarray(_image(jnp.asarray(blocks), jnp.asarray(start_block)))
    assert img.shape == (2 * H, 2 * W) and set(np.unique(img).tolist()) <= {127, 195, 208}
    f1, s1 = preprocess_image(img, CFG)
    np.testing.assert_array_equal(f1, free)
    np.testing.assert_array_equal(s1, start)
    np.testing.assert_array_equal(np.asarray(gen.start_cell_of_block(jnp.asarray(start_block), CFG)), start)
    f2, s2 = preprocess_image(render_image(free, start), CFG)
    np.testing.assert_array_equal(f2, free)
    np.testing.assert_array_equal(s2, start)
    again = gen.generate_map(jax.random.PRNGKey(seed), CFG)
    np.testing.assert_array_equal(np.asarray(again[0]), free)
    np.testing.assert_array_equal(np.asarray(again[1]), start)


# ---- (b) graph invariants ----------------------------------------------------------------------

def check_nodes_and_edges(g, belief, start):
    """Nodes are the lattice slots free in the belief; edges join two nodes that are lattice
    neighbours, both ways, exactly when the line between them is clear in either direction;
    every node has its self edge."""
    cells, inb = lattice_cells(start)
    np.testing.assert_array_equal(g.cells, cells)
    valid = np.zeros(N, bool)
    valid[free_nodes(belief, start)] = True
    np.testing.assert_array_equal(g.valid, valid, "nodes are not the free lattice slots")
    e = g.edges
    assert e.shape == (N, K) and e.dtype == bool
    assert not (e & ~(valid[:, None] & INSIDE & valid[NBR])).any(), "edge touching a non-node"
    rev = e[NBR, K - 1 - np.arange(K)[None, :]]
    assert not (INSIDE & (e != rev)).any(), "edges not symmetric"
    np.testing.assert_array_equal(e[:, SELF], valid, "self edge not exactly on nodes")
    free = belief == FREE
    for a in np.flatnonzero(valid):
        for k in np.flatnonzero(INSIDE[a] & valid[NBR[a]]):
            b = NBR[a, k]
            want = clear(free, cells[a], cells[b]) or clear(free, cells[b], cells[a])
            assert e[a, k] == want, f"edge {a} -> {b} is {e[a, k]}, line of sight says {want}"


def check_frontiers(g, belief, start):
    """Frontier points: one per voxel (aligned to the start) holding frontier cells, the cell
    nearest the voxel's lower corner (ties row-major), voxels in row-major order, truncated to
    the padding with an overflow flag; padding rows are 0."""
    fr = g.frontiers
    v, pad = CFG.voxel_cells, CFG.max_frontiers
    fy, fx = np.nonzero(frontier_mask(belief))
    vx, ix = np.divmod(fx - start[0], v)
    vy, iy = np.divmod(fy - start[1], v)
    best: dict[tuple[int, int], tuple] = {}
    for cx, cy, a, b, c, d in zip(fx, fy, vx, vy, ix, iy):
        key = (int(b), int(a))  # row-major voxel order
        cand = (int(c * c + d * d), int(d * v + c), int(cx), int(cy))
        if key not in best or cand < best[key]:
            best[key] = cand
    want = [best[key][2:] for key in sorted(best)]
    assert int(fr.count) == len(want)
    assert bool(fr.overflow) == (len(want) > pad)
    m = min(len(want), pad)
    np.testing.assert_array_equal(fr.mask, np.arange(pad) < m)
    got = [tuple(map(int, c)) for c in fr.cells[:m]]
    assert got == want[:m], "frontier points differ from one-per-voxel down-sampling"
    assert not fr.cells[m:].any()


def check_utility(g, belief, visited):
    """Utility counts the frontier points within the utility range that a node sees (line of
    sight from the node; the point itself untested); counts <= min_utility, visited nodes and
    non-nodes have utility 0."""
    u = g.utility
    assert u.dtype == np.int32 and (u >= 0).all()
    assert not u[~g.valid | visited].any(), "utility on a visited node or a non-node"
    assert not ((u > 0) & (u <= CFG.min_utility)).any()
    free = belief == FREE
    pts = g.frontiers.cells[g.frontiers.mask]
    nodes = np.flatnonzero(g.valid)
    counts = np.zeros(N, np.int64)
    rng2 = CFG.utility_cells ** 2
    for p in pts:
        d2 = ((g.cells[nodes] - p) ** 2).sum(-1)
        for n in nodes[d2 < rng2]:
            counts[n] += clear(free, g.cells[n], p)
    want = np.where((counts <= CFG.min_utility) | visited | ~g.valid, 0, counts)
    bad = np.flatnonzero(u != want)
    assert not bad.size, f"utility at slots {bad[:6].tolist()}: got {u[bad[:6]].tolist()}, want {want[bad[:6]].tolist()}"


def check_paths_and_guidepost(g, robot):
    """dist / pred are shortest paths over the edges from the robot's node (every edge relaxed,
    every reachable node's predecessor tight, unreachable = the component not holding the
    robot); the guidepost is the predecessor chain from the robot to a nearest node with
    utility, empty when there is none."""
    valid, e, dist, pred = g.valid, g.edges, g.dist, g.pred
    assert int(g.robot) == robot and valid[robot]
    # the robot's component over the edges (breadth first)
    seen, todo = {robot}, [robot]
    while todo:
        a = todo.pop()
        for k in np.flatnonzero(e[a]):
            if int(NBR[a, k]) not in seen:
                seen.add(int(NBR[a, k]))
                todo.append(int(NBR[a, k]))
    reach = np.zeros(N, bool)
    reach[list(seen)] = True
    np.testing.assert_array_equal(dist < UNREACHABLE, reach, "reachable set is not the robot's component")
    assert dist[robot] == 0.0 and pred[robot] == -1
    assert (pred[~reach] == -1).all()
    a, k = np.nonzero(e & reach[:, None])
    assert (dist[NBR[a, k]] <= dist[a] + LENGTHS[k] + 1e-3).all(), "an edge is not relaxed"
    for b in np.flatnonzero(reach):
        if b == robot:
            continue
        p = int(pred[b])
        ks = np.flatnonzero((NBR[p] == b) & INSIDE[p] & e[p])
        assert p >= 0 and ks.size == 1 and ks[0] != SELF, f"pred of {b} is {p}, not a neighbour by an edge"
        assert abs(dist[p] + LENGTHS[ks[0]] - dist[b]) < 1e-3, f"pred of {b} is not tight"
    targets = np.flatnonzero((g.utility > 0) & reach)
    guide = g.guidepost
    if not targets.size:
        assert not guide.any(), "guidepost without a reachable node with utility"
        return
    on = np.flatnonzero(guide)
    assert robot in on
    t = int(on[np.argmax(dist[on])])
    assert g.utility[t] > 0 and abs(dist[t] - dist[targets].min()) < 1e-4, "guidepost does not end at a nearest utility node"
    chain, n = [], t
    while n >= 0 and len(chain) <= N:
        chain.append(n)
        n = int(pred[n])
    assert chain[-1] == robot and sorted(chain) == on.tolist(), "guidepost is not the predecessor chain"


def check_observation(g, robot):
    """The DARE observation: features finite, (x, y) relative to the robot / 192 m, utility / 39,
    guidepost, occupancy -1 at the robot, 0 on non-nodes; masks and the robot's edges are the
    graph's; the stored corpus record (valid, utility, guidepost, robot) gives the same
    features."""
    o = jax.tree_util.tree_map(np.asarray, _observe(g))
    f, v = o.node_features, g.valid
    assert f.shape == (N, 5) and f.dtype == np.float32 and np.isfinite(f).all()
    rel = (g.cells - g.cells[robot]).astype(np.float32) * np.float32(CFG.cell_size) / np.float32(POS_SCALE_M)
    np.testing.assert_allclose(f[v, :2], rel[v], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(f[v, 2], g.utility[v] / UTILITY_SCALE, rtol=1e-6)
    np.testing.assert_array_equal(f[v, 3], g.guidepost[v])
    np.testing.assert_array_equal(f[:, 4], np.where(np.arange(N) == robot, -1.0, 0.0))
    assert not f[~v].any()
    np.testing.assert_array_equal(o.node_mask, v)
    np.testing.assert_array_equal(o.edge_mask, g.edges)
    np.testing.assert_array_equal(o.robot_nbr, NBR[robot])
    np.testing.assert_array_equal(o.robot_edge, g.edges[robot])
    np.testing.assert_array_equal(node_features(v, g.utility, g.guidepost, robot, CFG), f)


def check_authors_layout(g, robot):
    """The authors' 360-padded tensors: the nodes compacted in slot order with their features,
    the padding mask, a dense edge mask (0 = edge) holding exactly the graph's edges, the
    robot's compact index and its edges' compact indices."""
    o = _observe(g)
    f = np.asarray(o.node_features)
    a = jax.tree_util.tree_map(np.asarray, _authors(o))
    nodes = np.flatnonzero(g.valid)
    n = nodes.shape[0]
    assert not a["overflow"] and n <= AUTHORS_PAD
    np.testing.assert_array_equal(a["node_inputs"][:n], f[nodes])
    assert not a["node_inputs"][n:].any()
    np.testing.assert_array_equal(a["node_padding_mask"][0], np.arange(AUTHORS_PAD) >= n)
    compact = np.full(N, -1)
    compact[nodes] = np.arange(n)
    dense = np.zeros((AUTHORS_PAD, AUTHORS_PAD), bool)
    r, k = np.nonzero(g.edges)
    dense[compact[r], compact[NBR[r, k]]] = True
    np.testing.assert_array_equal(a["edge_mask"] == 0, dense)
    assert int(a["current_index"]) == compact[robot]
    redges = compact[NBR[robot, np.flatnonzero(g.edges[robot])]]
    m = redges.shape[0]
    np.testing.assert_array_equal(a["current_edge"][:m, 0], redges)
    np.testing.assert_array_equal(a["edge_padding_mask"][0], np.arange(K) >= m)


def check_graph(g, belief, start, robot, visited):
    check_nodes_and_edges(g, belief, start)
    check_frontiers(g, belief, start)
    check_utility(g, belief, visited)
    check_paths_and_guidepost(g, robot)
    check_observation(g, robot)


@props(10)
@given(seeds, st.lists(picks, min_size=1, max_size=6))
def test_graph_invariants_along_random_episodes(seed, hops):
    """An episode on a generated map (sense at the start, hop along a random edge of the
    robot's node, sense at every node reached, rebuild the graph): the belief only grows and
    agrees with the ground truth, its free space is one 4-connected piece holding the robot,
    and every step's graph obeys the graph rules and converts to the authors' layout."""
    _, _, free, start = generated(seed)
    truth = np.where(free, FREE, OCCUPIED)
    robot = slot_of_cell(start, start)
    visited = np.zeros(N, bool)
    visited[robot] = True
    b = _sense(jnp.full((H, W), UNKNOWN, jnp.int8), jnp.asarray(free), jnp.asarray(start, jnp.int32))
    known = np.zeros((H, W), bool)
    for t in range(len(hops) + 1):
        belief = np.asarray(b)
        assert (known <= (belief != UNKNOWN)).all(), f"step {t}: a known cell became unknown"
        known = belief != UNKNOWN
        np.testing.assert_array_equal(belief[known], truth[known], f"step {t}: belief disagrees with the map")
        lab, _ = ndimage.label(belief == FREE)
        cell = lattice_cells(start)[0][robot]
        assert lab[cell[1], cell[0]] > 0 and lab.max() == 1, f"step {t}: free belief is not one 4-connected piece"
        g = graph_of(belief, start, robot, visited)
        check_graph(g, belief, start, robot, visited)
        check_authors_layout(g, robot)
        if t == len(hops):
            break
        ks = np.flatnonzero(g.edges[robot] & (np.arange(K) != SELF))
        if not ks.size:
            break
        robot = int(NBR[robot, ks[hops[t] % ks.size]])
        visited[robot] = True
        b = _sense(b, jnp.asarray(free), jnp.asarray(g.cells[robot], jnp.int32))


@props(40)
@example(speckled_case())
@given(st.booleans().flatmap(lambda c: patch_cases(connected=c)))
def test_graph_invariants_on_random_patch_beliefs(case):
    """On arbitrary beliefs (random patches, connected free space or not, any start cell) the
    graph obeys the graph rules."""
    belief, start, robot, visited = case
    check_graph(graph_of(belief, start, robot, visited), belief, start, robot, visited)


def _single_free_cell_at_slot_0():
    b = np.full((H, W), UNKNOWN, np.int8)
    b[0, 0] = FREE
    visited = np.zeros(N, bool)
    visited[0] = True
    return b, np.array([0, 0], np.int32), 0, visited


@props(25)
@example(_single_free_cell_at_slot_0())
@given(patch_cases(connected=True))
def test_authors_layout_on_random_patch_beliefs(case):
    """On arbitrary beliefs the authors' 360-padded tensors hold the graph (nodes, features,
    edges, the robot's index and edges)."""
    belief, start, robot, visited = case
    check_authors_layout(graph_of(belief, start, robot, visited), robot)


# ---- (c) onboard NumPy graph == JAX graph ------------------------------------------------------

SETTINGS = onboard.GraphSettings(node_cells=KC, cell_size=CFG.cell_size, utility_cells=CFG.utility_cells,
                                 voxel_cells=CFG.voxel_cells, min_utility=CFG.min_utility,
                                 neighbour_radius=CFG.neighbour_radius, max_frontiers=CFG.max_frontiers)


def check_parity(belief, start, robot, visited, robot_listed: bool = True):
    """The onboard graph of the belief (anchored at the start cell, robot at its node, the
    same visited nodes; the robot's own node listed among them or left to ``visit_robot``)
    has the JAX graph's nodes, cells, edges, utility, frontier points, distances,
    predecessors, guidepost and node features."""
    g = graph_of(belief, start, robot, visited)
    lw = CFG.lattice_w
    i0, j0 = int(start[1]) // KC, int(start[0]) // KC
    vis = {(int(s) // lw - i0, int(s) % lw - j0) for s in np.flatnonzero(visited)
           if robot_listed or s != robot}
    og = onboard.build_graph(belief, start, g.cells[robot], vis, SETTINGS)
    slot = (og.ij[:, 0] + i0) * lw + og.ij[:, 1] + j0
    np.testing.assert_array_equal(slot, np.flatnonzero(g.valid), "node sets differ")
    np.testing.assert_array_equal(og.cells, g.cells[slot])
    assert slot[og.robot] == robot
    np.testing.assert_array_equal(og.offsets, lattice.neighbour_offsets(CFG))
    np.testing.assert_array_equal(np.where(og.nbr < og.n, slot[np.minimum(og.nbr, og.n - 1)], -1),
                                  np.where(INSIDE & g.valid[NBR], NBR, -1)[slot])
    np.testing.assert_array_equal(og.edge, g.edges[slot], "edges differ")
    assert og.n_frontiers == int(g.frontiers.count)
    np.testing.assert_array_equal(og.frontiers, g.frontiers.cells[g.frontiers.mask])
    np.testing.assert_array_equal(og.utility, g.utility[slot], "utility differs")
    reach = og.dist < UNREACHABLE
    np.testing.assert_array_equal(reach, g.dist[slot] < UNREACHABLE)
    assert np.abs(og.dist[reach] - g.dist[slot][reach]).max(initial=0) < 1e-3, "distances differ"
    np.testing.assert_array_equal(np.where(og.pred >= 0, slot[og.pred], -1), g.pred[slot], "predecessors differ")
    np.testing.assert_array_equal(og.guidepost, g.guidepost[slot], "guidepost differs")
    assert not g.guidepost[~g.valid].any()
    feats = np.asarray(_observe(g).node_features)
    assert np.abs(og.features - feats[slot]).max() < 1e-6, "node features differ"


@props(20)
@given(sweep_cases(), st.booleans())
def test_onboard_graph_matches_jax_on_sensor_sweeps(case, robot_listed):
    """Beliefs from random sensor sweeps on generated maps: onboard graph == JAX graph."""
    belief, start, robot, visited, _ = case
    check_parity(belief, start, robot, visited, robot_listed)


def diagonal_rooms_case():
    """Two free rooms that touch only at one corner (8-connected, not 4-connected), the rest
    occupied, one unknown strip for frontiers; the robot in the upper-right room."""
    b = np.full((H, W), OCCUPIED, np.int8)
    b[:50, 50:] = FREE
    b[50:, :50] = FREE
    b[90:, :30] = UNKNOWN
    start = np.array([75, 25], np.int32)
    robot = slot_of_cell(start, start)
    visited = np.zeros(N, bool)
    visited[robot] = True
    return b, start, robot, visited


@props(60)
@example(speckled_case(), False)
@example(diagonal_rooms_case(), True)
@given(patch_cases(connected=True), st.booleans())
def test_onboard_graph_matches_jax_on_random_patch_beliefs(case, robot_listed):
    """Random patch beliefs whose free space is one 8-connected piece (the onboard graph keeps
    the robot's piece, the JAX graph all free nodes: the same nodes here): onboard == JAX."""
    check_parity(*case, robot_listed)
