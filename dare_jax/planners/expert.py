"""The ground-truth demonstration planner: the paper's "Optimal" (Algorithm 1).

It sees the ground truth, and follows the authors' ``GroundTruthPlanner`` (marmotlab/DARE,
``classes/planner/ground_truth_planner.py``). Once per map (``prepare``): the lattice graph
on the ground-truth free space and its all-pairs shortest path lengths (Floyd-Warshall in
JAX); the ground-truth frontier cells, i.e. free cells (0.4 m, not down-sampled) with 2 to
7 non-free cells among their 8 neighbours (the map outside counts as free, the documented frontier
rule on the ground truth with every non-free cell unknown); and which of them each node
observes (within the utility range with line of sight on the ground truth, the same
stencil kernel as the belief utility).

Each step (the authors' ``update_ground_truth_graph`` and ``plan_coverage_paths``):

* walls the belief has seen are merged in: a frontier cell stays a target while it is not
  free in the belief and at least 2 of its non-free neighbours are not yet seen occupied;
* a node's targets are the live ground-truth cells it observes plus the belief's frontier
  points its belief node observes (so the robot is also led to what ends the episode);
  a node with at most 1 target (the utility rule), and every node the robot has stood
  on, drops out for the rest of the episode;
* ``tries`` probabilistic greedy set covers (sample a node with probability proportional to
  the targets it still covers, remove those, drop nodes left with at most 1, repeat) run
  vectorised; each chosen set gets the shortest open tour from the robot (JAX nearest
  neighbour + 2-opt + or-opt on the all-pairs distances); the shortest tour wins and the
  robot takes one hop along the shortest path to its first viewpoint (where paths tie, the
  longest hop, then the one pointing most nearly at it: ``hop_tie_break``). When the targets did
  not change since the last step, the last viewpoints are reused (no new set cover), and
  the robot keeps heading for its last target while it still covers something. With no
  viewpoint left but utility in the belief, it goes to the nearest node with utility.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from flax import struct

from dare_jax.belief.types import Frontiers
from dare_jax.core.cells import FREE, OCCUPIED
from dare_jax.core.config import EnvConfig
from dare_jax.graph import lattice
from dare_jax.graph.graph import INF, edge_table
from dare_jax.graph.utility import fold_observations, observations
from dare_jax.planners import register
from dare_jax.planners.base import Planner
from dare_jax.planners.classic import nearest_act
from dare_jax.planners.tour import solve_open_tour


@struct.dataclass
class MapPrep:
    valid: jax.Array  # bool[N] lattice slot free in the ground truth
    edges: jax.Array  # bool[N, K] ground-truth graph
    apsp: jax.Array  # float32[N, N] all-pairs shortest path lengths (metres), INF unreachable
    f_cells: jax.Array  # int32[F, 2] ground-truth frontier cells
    f_mask: jax.Array  # bool[F]
    nb_cells: jax.Array  # int32[F, 8, 2] their 8 neighbour cells (clipped to the map)
    nb_wall: jax.Array  # bool[F, 8] neighbour inside the map and not free in the ground truth
    obs_node: jax.Array  # int32[F, P] observer slots per frontier cell (stencil)
    obs_sees: jax.Array  # bool[F, P]
    cover_bits: jax.Array  # uint32[N, F / 32] node n observes frontier cell f (bit f)
    overflow: jax.Array  # bool: more ground-truth frontier cells than the padding


@struct.dataclass
class ExpertState:
    key: jax.Array
    prep: MapPrep
    out: jax.Array  # bool[N] nodes dropped for the episode (stood on, or at most 1 target once)
    last_live: jax.Array  # bool[F] live ground-truth frontier cells at the last set cover
    last_points: jax.Array  # int32[Fb, 2] belief frontier points then (padding rows -1)
    last_chosen: jax.Array  # bool[N] viewpoints chosen then
    last_target: jax.Array  # int32 viewpoint the robot was heading for (-1 none)


def floyd_warshall(edges: jax.Array, valid: jax.Array, cfg: EnvConfig) -> jax.Array:
    nbr = jnp.asarray(lattice.neighbour_table(cfg)[0])
    length = jnp.asarray(lattice.edge_lengths(cfg))
    n = cfg.n_nodes
    d = jnp.full((n, n), INF, jnp.float32)
    rows = jnp.broadcast_to(jnp.arange(n)[:, None], nbr.shape)
    d = d.at[rows, nbr].min(jnp.where(edges, length[None, :], INF))
    d = d.at[jnp.arange(n), jnp.arange(n)].set(jnp.where(valid, 0.0, INF))

    def body(k, d):
        return jnp.minimum(d, d[:, k, None] + d[None, k, :])

    return jax.lax.fori_loop(0, n, body, d)


NEIGHBOURS_8 = tuple((dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dx, dy) != (0, 0))


def ground_truth_frontiers(free_gt: jax.Array, max_cells: int):
    """Free cells with 2 to 7 non-free 8-neighbours inside the map (outside counts as free,
    as the authors' ``get_frontier_in_map`` pads), padded: (cells int32[F, 2], mask,
    overflow, neighbour cells int32[F, 8, 2], neighbour is a wall bool[F, 8])."""
    occ = jnp.pad(~free_gt, 1, constant_values=False)
    h, w = free_gt.shape
    n_walls = sum(occ[1 + dy:1 + dy + h, 1 + dx:1 + dx + w].astype(jnp.int32) for dx, dy in NEIGHBOURS_8)
    front = free_gt & (n_walls >= 2) & (n_walls <= 7)
    count = front.sum()
    (flat,) = jnp.nonzero(front.reshape(-1), size=max_cells, fill_value=0)
    mask = jnp.arange(max_cells) < count
    cells = jnp.where(mask[:, None], jnp.stack([flat % w, flat // w], -1).astype(jnp.int32), 0)
    off = jnp.asarray(NEIGHBOURS_8, jnp.int32)  # [8, 2] (dx, dy)
    nb = cells[:, None, :] + off[None]
    inside = (nb[..., 0] >= 0) & (nb[..., 0] < w) & (nb[..., 1] >= 0) & (nb[..., 1] < h)
    nb = jnp.stack([jnp.clip(nb[..., 0], 0, w - 1), jnp.clip(nb[..., 1], 0, h - 1)], -1)
    wall = inside & ~free_gt[nb[..., 1], nb[..., 0]] & mask[:, None]
    return cells, mask, count > max_cells, nb, wall


def live_frontiers(prep: "MapPrep", belief: jax.Array) -> jax.Array:
    """bool[F]: ground-truth frontier cells still to observe: not free in the belief, and at
    least 2 of their non-free neighbours not yet seen occupied (the authors write the
    belief's walls into their ground-truth map and recompute the frontiers)."""
    seen_free = belief[prep.f_cells[:, 1], prep.f_cells[:, 0]] == FREE
    unknown_walls = prep.nb_wall & (belief[prep.nb_cells[..., 1], prep.nb_cells[..., 0]] != OCCUPIED)
    return prep.f_mask & ~seen_free & (unknown_walls.sum(-1) >= 2)


def dense_cover(node: jax.Array, sees: jax.Array, n_nodes: int, width: int) -> jax.Array:
    """bool[N, width]: node n observes point f, from the stencil pairs ``node, sees [F, P]``."""
    f, p = node.shape
    fid = jnp.broadcast_to(jnp.arange(f)[:, None], (f, p))
    dense = jnp.zeros((n_nodes, width), jnp.bool_)
    return dense.at[node.reshape(-1), fid.reshape(-1)].max(sees.reshape(-1))


def prepare(free_gt: jax.Array, start: jax.Array, cfg: EnvConfig, max_cells: int = 4096) -> MapPrep:
    gt_belief = jnp.where(free_gt, FREE, OCCUPIED).astype(jnp.int8)
    cells, inb = lattice.node_cells(start, cfg)
    h, w = free_gt.shape
    valid = inb & free_gt[jnp.clip(cells[:, 1], 0, h - 1), jnp.clip(cells[:, 0], 0, w - 1)]
    edges = edge_table(gt_belief, cells, valid, cfg)
    apsp = floyd_warshall(edges, valid, cfg)
    f_cells, f_mask, f_over, nb_cells, nb_wall = ground_truth_frontiers(free_gt, max_cells)
    fr = Frontiers(cells=f_cells, mask=f_mask, count=f_mask.sum().astype(jnp.int32), overflow=f_over)
    obs_node, obs_sees = observations(gt_belief, fr, start, valid, cfg)
    dense = dense_cover(obs_node, obs_sees, cfg.n_nodes, obs_node.shape[0])
    return MapPrep(valid=valid, edges=edges, apsp=apsp, f_cells=f_cells, f_mask=f_mask, nb_cells=nb_cells,
                   nb_wall=nb_wall, obs_node=obs_node, obs_sees=obs_sees, cover_bits=pack_bits(dense),
                   overflow=f_over)


def pack_bits(x: jax.Array) -> jax.Array:
    """bool[..., F] (F a multiple of 32) -> uint32[..., F / 32]."""
    f = x.shape[-1]
    words = x.reshape(x.shape[:-1] + (f // 32, 32)).astype(jnp.uint32)
    return jnp.sum(words << jnp.arange(32, dtype=jnp.uint32), axis=-1, dtype=jnp.uint32)


# the covers recount what each candidate still covers in blocks of this many rows and words
COVER_ROWS, COVER_WORDS = 32, 64


def weighted_index(w: jax.Array, r: jax.Array) -> jax.Array:
    """Index k with probability ``w[k] / sum(w)`` (int32 weights, not all 0) for ``r`` a
    uniform uint32: the inverse of the cumulative weights at ``r mod sum(w)``, found in two
    levels (row sums of a near-square layout, then the chosen row), which is much cheaper
    than a cumulative sum over all of ``w`` on the CPU. The modulo leaves each index's
    probability exact to a relative ``sum(w) / 2**32`` (below 1e-4 for the sums of the
    ground-truth planner's covers, a few hundred thousand at most)."""
    n = w.shape[0]
    cols = max(1, math.ceil(math.sqrt(n)))
    rows = -(-n // cols)
    wp = jnp.pad(w, (0, rows * cols - n)).reshape(rows, cols)
    row_sum = wp.sum(1)
    upto = jnp.cumsum(row_sum)
    total = jnp.maximum(upto[-1], 1)
    target = (r % total.astype(jnp.uint32)).astype(jnp.int32)
    i = jnp.minimum(jnp.sum(upto <= target), rows - 1)
    within = target - (upto[i] - row_sum[i])
    c = jnp.sum(jnp.cumsum(wp[i]) <= within)
    return i * cols + c


def bitset_covers(keys: jax.Array, cover_bits: jax.Array, uncovered: jax.Array, candidate: jax.Array,
                  max_viewpoints: int, min_gain: int = 1) -> jax.Array:
    """Probabilistic greedy set covers on bitsets, one a key -> chosen bool[tries, N].

    ``cover_bits`` uint32[N, W], ``uncovered`` uint32[W] (targets still to cover). Each
    pick samples a node with probability proportional to the popcount of what it still
    covers, among the nodes that still cover at least ``min_gain`` targets (the authors
    drop a node left with at most 1: ``min_gain = 2``); stops when none is left.

    The candidates' rows, and the words any of them has a target in, are gathered to the
    front once for all tries, so each pick recounts only the blocks of ``COVER_ROWS`` rows x
    ``COVER_WORDS`` words that hold them; a pick is one uniform uint32 (``weighted_index``),
    drawn for every pick of a try up front.
    """
    n, w = cover_bits.shape
    size = -(-n // COVER_ROWS) * COVER_ROWS
    (rows,) = jnp.nonzero(candidate, size=size, fill_value=n)
    bits = jnp.where((rows < n)[:, None], cover_bits[jnp.minimum(rows, n - 1)], jnp.uint32(0))
    used = (bits != 0).any(0)  # words any candidate has a target in
    (words,) = jnp.nonzero(used, size=-(-w // COVER_WORDS) * COVER_WORDS, fill_value=w)
    bits = jnp.where((words < w)[None, :], bits[:, jnp.minimum(words, w - 1)], jnp.uint32(0))
    uncovered = jnp.where(words < w, uncovered[jnp.minimum(words, w - 1)], jnp.uint32(0))
    row_blocks = (candidate.sum() + COVER_ROWS - 1) // COVER_ROWS
    word_blocks = (used.sum() + COVER_WORDS - 1) // COVER_WORDS

    def recount(left):
        def block(b, rem):
            rb, wb = jnp.divmod(b, word_blocks)
            part = jax.lax.dynamic_slice(bits, (rb * COVER_ROWS, wb * COVER_WORDS), (COVER_ROWS, COVER_WORDS))
            part = part & jax.lax.dynamic_slice_in_dim(left, wb * COVER_WORDS, COVER_WORDS)[None, :]
            got = jax.lax.dynamic_slice_in_dim(rem, rb * COVER_ROWS, COVER_ROWS)
            got = got + jax.lax.population_count(part).sum(-1, dtype=jnp.int32)
            return jax.lax.dynamic_update_slice_in_dim(rem, got, rb * COVER_ROWS, 0)

        return jax.lax.fori_loop(0, row_blocks * word_blocks, block, jnp.zeros(size, jnp.int32))

    rem0 = recount(uncovered)

    def one(key):
        draws = jax.random.bits(key, (max_viewpoints,), jnp.uint32)

        def cond(c):
            i, _, _, rem = c
            return (i < max_viewpoints) & (rem.max() >= min_gain)

        def body(c):
            i, chosen, left, rem = c
            k = weighted_index(jnp.where(rem >= min_gain, rem, 0), draws[i])
            left = left & ~bits[k]
            return i + 1, chosen.at[rows[k]].set(True, mode="drop"), left, recount(left)

        return jax.lax.while_loop(cond, body, (jnp.int32(0), jnp.zeros(n, jnp.bool_), uncovered, rem0))[1]

    return jax.vmap(one)(keys)


def node_targets(prep: MapPrep, state, cfg: EnvConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(target bits uint32[N, W], live ground-truth cells bool[F], belief frontier points
    int32[Fb, 2] with -1 padding): each node's targets this step, the live ground-truth
    frontier cells it observes then the belief frontier points its belief node observes."""
    g = state.graph
    live = live_frontiers(prep, state.belief)
    gt_bits = prep.cover_bits & pack_bits(live)[None, :]
    points = jnp.where(g.frontiers.mask[:, None], g.frontiers.cells, -1)
    return jnp.concatenate([gt_bits, belief_bits(state, cfg)], -1), live, points


def belief_bits(state, cfg: EnvConfig) -> jax.Array:
    """uint32[N, Fb / 32]: node n observes belief frontier point f (bit f), computed a word
    (32 points) at a time up to the real count (``fold_observations``); a node is at most
    once among a point's observers, so adding each observer's bit sets it."""
    g = state.graph
    words = -(-g.frontiers.cells.shape[0] // 32)
    bit = jnp.uint32(1) << jnp.arange(32, dtype=jnp.uint32)

    def word(c, node, sees, out):  # node, sees [32, P]
        col = jnp.zeros(cfg.n_nodes, jnp.uint32).at[node.reshape(-1)].add(
            jnp.where(sees, bit[:, None], jnp.uint32(0)).reshape(-1))
        return jax.lax.dynamic_update_slice_in_dim(out, col[:, None], c, 1)

    return fold_observations(state.belief, g.frontiers, state.start, g.valid, cfg, word,
                             jnp.zeros((cfg.n_nodes, words), jnp.uint32), 32)


def viewpoint_tour(apsp: jax.Array, robot: jax.Array, chosen: jax.Array, max_viewpoints: int, iters: int,
                   restarts: int, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The shortest open tour from ``robot`` through the ``chosen`` viewpoints (bool[N]) ->
    (its first viewpoint's slot, -1 for none; its length, INF for no viewpoint)."""
    (slots,) = jnp.nonzero(chosen, size=max_viewpoints, fill_value=0)
    active = jnp.arange(max_viewpoints) < chosen.sum()
    order, cost = solve_open_tour(apsp[robot, slots], apsp[slots][:, slots], active, iters, restarts, key)
    first = jnp.where(order[0] >= 0, slots[jnp.maximum(order[0], 0)], -1)
    return first, jnp.where(active.any(), cost, INF)


TIE_M = 1e-2  # paths within this many metres of the shortest count as ties


def hop_tie_break(via: jax.Array, robot: jax.Array, target: jax.Array, off: jax.Array, length: jax.Array,
                  lattice_w: int) -> jax.Array:
    """Neighbour slot of the hop to take, given ``via[k]`` (path length to the target through
    neighbour k, INF where k is no edge).

    Of the hops that start a shortest path, take the longest (the authors' Dijkstra paths
    reach a node by its direct edge before the two half-length hops that tie with it), then
    the one pointing most nearly at the target. Unlike the first neighbour in slot order,
    this choice does not depend on the lattice's orientation (up to exact mirror ties), so
    the demonstrations agree with their rotated and flipped copies (``augment``), and the
    expert takes fewer, longer hops for the same distance.
    """
    ti, tj = jnp.divmod(target, lattice_w)
    ri, rj = jnp.divmod(robot, lattice_w)
    d = jnp.stack([tj - rj, ti - ri]).astype(jnp.float32)
    cos = (off @ d) / (jnp.maximum(length, 1e-6) * jnp.maximum(jnp.linalg.norm(d), 1e-6))
    # lengths differ by >= 0.9 m between offset classes, so 1e-3 * cos only orders equal lengths
    score = jnp.where(via <= via.min() + TIE_M, length + 1e-3 * cos, -jnp.inf)
    return jnp.argmax(score)


# version 2: a set-cover pick is one uniform draw through the cumulative weights (version 1
# drew Gumbel noise for every node), the same distribution from other draws
VERSION = 2


# cached: an equal call returns the same Planner, so jit reuses its compiled rollout
@functools.lru_cache(maxsize=None)
def make_expert(cfg: EnvConfig, tries: int = 10, max_viewpoints: int = 48, tour_iters: int = 128,
                restarts: int = 1, max_cells: int = 4096) -> Planner:
    if max_cells % 32:
        raise ValueError(f"max_cells must be a multiple of 32, got {max_cells}")
    nbr_t = jnp.asarray(lattice.neighbour_table(cfg)[0])
    length_t = jnp.asarray(lattice.edge_lengths(cfg))
    off_t = jnp.asarray(lattice.neighbour_offsets(cfg), jnp.float32)
    v = max_viewpoints

    def init(key, state):
        prep = prepare(state.free_gt, state.start, cfg, max_cells)
        f, fb = prep.f_mask.shape[0], state.graph.frontiers.cells.shape[0]
        return ExpertState(key=key, prep=prep, out=jnp.zeros(cfg.n_nodes, jnp.bool_),
                           last_live=jnp.zeros(f, jnp.bool_), last_points=jnp.full((fb, 2), -1, jnp.int32),
                           last_chosen=jnp.zeros(cfg.n_nodes, jnp.bool_), last_target=jnp.int32(-1))

    def act(es: ExpertState, state):
        prep = es.prep
        g = state.graph
        key, k_try, k_tour = jax.random.split(es.key, 3)
        robot = g.robot
        bits, live, points = node_targets(prep, state, cfg)
        count = jax.lax.population_count(bits).sum(-1)
        out = es.out | (count <= 1) | state.visited | (jnp.arange(cfg.n_nodes) == robot)
        bits = jnp.where(out[:, None], jnp.uint32(0), bits)
        reach = prep.apsp[robot] < INF
        candidate = prep.valid & reach & ~out
        same = jnp.all(live == es.last_live) & jnp.all(points == es.last_points) & jnp.all(out == es.out)
        uncovered = jnp.full(bits.shape[1], 0xFFFFFFFF, jnp.uint32)
        covers = bitset_covers(jax.random.split(k_try, tries), bits, uncovered, candidate, v, min_gain=2)
        covers = jnp.where(same, jnp.broadcast_to(es.last_chosen, covers.shape), covers)

        firsts, costs = jax.vmap(lambda c, k: viewpoint_tour(prep.apsp, robot, c, v, tour_iters, restarts, k))(
            covers, jax.random.split(k_tour, tries))
        best = jnp.argmin(costs)
        # Nothing new seen since the last step: keep heading for the last target while it
        # still covers something (re-solving from the next node can flip the tour's first
        # viewpoint back and forth between two nodes forever).
        lt = jnp.maximum(es.last_target, 0)
        keep = same & (es.last_target >= 0) & candidate[lt]
        target = jnp.where(keep, es.last_target, firsts[best])
        # one hop along a shortest ground-truth path that is also an edge the robot sees
        nb = nbr_t[robot]
        tgt = jnp.maximum(target, 0)
        via = jnp.where(g.edges[robot] & (nb != robot), length_t + prep.apsp[nb, tgt], INF)
        k = hop_tie_break(via, robot, tgt, off_t, length_t, cfg.lattice_w)
        has = (target >= 0) & (via[k] < INF)
        fb_hop, _, fb_plan = nearest_act((), state)
        hop = jnp.where(has, nb[k], fb_hop)
        plan = jnp.full(fb_plan.shape, -1, jnp.int32).at[0].set(hop)
        plan = plan.at[1].set(jnp.where(has, target, -1))
        plan = jnp.where(has, plan, fb_plan)
        new = ExpertState(key=key, prep=prep, out=out, last_live=live, last_points=points, last_chosen=covers[best],
                          last_target=jnp.where(has, target, -1).astype(jnp.int32))
        return hop.astype(jnp.int32), new, plan

    return Planner("optimal", init, act, version=VERSION,
                   description=f"ground-truth set cover ({tries} tries) + open TSP (JAX), Algorithm 1")


register("optimal")(lambda cfg, **kw: make_expert(cfg, **kw))
