"""Parity of the informative graph and the episode step with the NumPy reference.

Along a route (each step hops to the first node of a reference shortest path toward the
nearest node with utility), on real DARE maps and synthetic room maps, the library's
graph must match the reference: node set, edge set, utilities, graph distances and the
guidepost target distance; the free belief must stay one component.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

sys.path.insert(0, os.path.dirname(__file__))
import reference as ref  # noqa: E402

from dare_jax.core.config import EnvConfig, small_config  # noqa: E402
from dare_jax.env import env as env_mod  # noqa: E402
from dare_jax.graph import lattice  # noqa: E402
from dare_jax.graph.graph import build_graph  # noqa: E402

FULL = EnvConfig()
SMALL = small_config()
# 60 x 60 cells with nodes every 2 m: enough nodes on a small map for long routes.
DENSE = small_config(node_resolution=2.0, sensor_footprint=1)  # documented sensor: routes long enough
N_STEPS = 6
BIG_DIST = 1e8  # the library marks unreachable nodes with dist 1e9


@functools.lru_cache(maxsize=None)
def jitted(cfg):
    reset = jax.jit(functools.partial(env_mod.reset, cfg=cfg))
    step = jax.jit(functools.partial(env_mod.step, cfg=cfg))
    graph = jax.jit(functools.partial(build_graph, cfg=cfg))
    return reset, step, graph


@pytest.fixture(scope="module")
def real_maps(dare_maps_dir):
    from dare_jax.maps.io import load_maps

    return load_maps(dare_maps_dir, FULL, limit=3)


# ---------------------------------------------------------------------------------------
# comparison of one library graph with the reference
# ---------------------------------------------------------------------------------------
def lib_edge_set(graph, cfg):
    nbr = lattice.neighbour_table(cfg)[0]
    edges = np.asarray(graph.edges)
    a, k = np.nonzero(edges)
    return set(zip(a.tolist(), nbr[a, k].tolist()))


def compare_graph(graph, belief, start, robot, visited, cfg, label):
    """Assert the library graph equals the reference one; return the reference graph."""
    want = ref.reference_graph(belief, start, robot, visited, cfg)
    valid = np.asarray(graph.valid)
    cells = np.asarray(graph.cells)
    got_nodes = set(np.nonzero(valid)[0].tolist())
    assert got_nodes == set(want["nodes"]), (
        f"{label}: nodes differ: only lib {sorted(got_nodes - set(want['nodes']))}, "
        f"only ref {sorted(set(want['nodes']) - got_nodes)}")
    for n, c in want["nodes"].items():
        assert tuple(cells[n]) == c, (label, n)
    got_edges = lib_edge_set(graph, cfg)
    assert got_edges == want["edges"], (
        f"{label}: edges differ: only lib {sorted(got_edges - want['edges'])[:6]}, "
        f"only ref {sorted(want['edges'] - got_edges)[:6]}")
    # frontier points used by the utility
    fr = graph.frontiers
    pts = {tuple(map(int, c)) for c in np.asarray(fr.cells)[np.asarray(fr.mask)]}
    assert int(fr.count) == want["n_points"], label
    if want["n_points"] <= cfg.max_frontiers:
        assert pts == set(want["points"]), label
    util = np.asarray(graph.utility)
    got_util = {n: int(util[n]) for n in want["nodes"]}
    bad = {n: (got_util[n], want["utility"][n]) for n in want["nodes"]
           if got_util[n] != want["utility"][n]}
    assert not bad, f"{label}: utility (lib, ref) differs at slots {dict(list(bad.items())[:6])}"
    assert (util[~valid] == 0).all(), f"{label}: invalid slots carry utility"
    dist = np.asarray(graph.dist)
    for n in range(cfg.n_nodes):
        if n in want["dist"]:
            assert abs(dist[n] - want["dist"][n]) < 1e-3, (
                f"{label}: dist of slot {n}: lib {dist[n]}, ref {want['dist'][n]}")
        else:
            assert dist[n] > BIG_DIST, f"{label}: slot {n} unreachable in ref, lib dist {dist[n]}"
    # guidepost: a shortest path from the robot to a nearest node with utility
    guide = np.asarray(graph.guidepost)
    if want["target"] is None:
        assert not guide.any(), f"{label}: guidepost set with no utility node reachable"
    else:
        on = np.nonzero(guide)[0]
        assert robot in on.tolist(), f"{label}: guidepost misses the robot's node"
        target = int(on[np.argmax(dist[on])])
        assert util[target] > 0, f"{label}: guidepost ends at slot {target} without utility"
        assert abs(dist[target] - want["target_dist"]) < 1e-3, (
            f"{label}: guidepost target distance lib {dist[target]}, ref {want['target_dist']}")
        assert target in want["targets"], (label, target, want["targets"])
        # the marked nodes form one chain robot -> target of tight edges
        pred = np.asarray(graph.pred)
        chain, n = [], target
        while n >= 0:
            chain.append(n)
            n = int(pred[n])
        assert sorted(chain) == sorted(on.tolist()), f"{label}: guidepost is not the pred chain"
        assert chain[-1] == robot
        for a, b in zip(chain[1:], chain[:-1]):  # a precedes b
            assert (a, b) in want["edges"], (label, a, b)
            ia, ja = divmod(a, cfg.lattice_w)
            ib, jb = divmod(b, cfg.lattice_w)
            hop = math.hypot(ia - ib, ja - jb) * cfg.node_resolution
            assert abs(want["dist"][a] + hop - want["dist"][b]) < 1e-3, (label, a, b)
    return want


def free_components(belief, connectivity):
    structure = np.ones((3, 3), bool) if connectivity == 8 else ndimage.generate_binary_structure(2, 1)
    _, n = ndimage.label(belief == ref.FREE, structure=structure)
    return n


# ---------------------------------------------------------------------------------------
# route
# ---------------------------------------------------------------------------------------
def run_route(free, start, cfg, label, n_steps=N_STEPS):
    reset, step, _ = jitted(cfg)
    state = reset(jax.random.PRNGKey(0), jnp.asarray(free), jnp.asarray(start, jnp.int32))
    belief_ref = np.full(free.shape, ref.UNKNOWN, np.int8)
    visited = set()
    robot = int(state.node)
    cells = np.asarray(state.graph.cells)
    assert tuple(cells[robot]) == tuple(int(v) for v in start), label
    distance = 0.0
    states = [state]
    hops = 0
    for t in range(n_steps + 1):
        visited.add(robot)
        belief_ref = ref.reference_sense(belief_ref, free, cells[robot], cfg)
        belief = np.asarray(state.belief)
        assert (belief == belief_ref).all(), f"{label} step {t}: belief differs"
        assert free_components(belief, 8) == 1, f"{label} step {t}: free belief not one 8-component"
        if cfg.sensor_footprint == 1:  # the 3 x 3 patch can join cells only diagonally
            assert free_components(belief, 4) == 1, f"{label} step {t}: free belief not one 4-component"
        np.testing.assert_array_equal(np.nonzero(np.asarray(state.visited))[0], sorted(visited))
        want = compare_graph(state.graph, belief, start, robot, visited, cfg, f"{label} step {t}")
        assert bool(state.done) == (sum(want["utility"].values()) == 0), label
        assert abs(float(state.distance) - distance) < 1e-3, label
        assert int(state.steps) == hops and int(state.refused) == 0, label
        if t == n_steps or want["target"] is None:
            break
        path = ref.reference_path(want["nodes"], want["edges"], want["dist"], want["target"], cfg)
        nxt = path[1]
        state, ok = step(state, jnp.int32(nxt))
        assert bool(ok), f"{label} step {t}: hop {robot} -> {nxt} refused"
        ia, ja = divmod(robot, cfg.lattice_w)
        ib, jb = divmod(nxt, cfg.lattice_w)
        distance += math.hypot(ia - ib, ja - jb) * cfg.node_resolution
        hops += 1
        robot = nxt
        assert int(state.node) == robot
        states.append(state)
    return states, hops


def test_route_parity_real_maps(real_maps):
    names, free, starts = real_maps
    total = 0
    for m in range(len(names)):
        _, hops = run_route(free[m], starts[m], FULL, names[m])
        assert hops >= 5, f"{names[m]}: route ended after {hops} hops"
        total += hops
    assert total >= 15


def synthetic_graph_maps():
    return [ref.random_rooms_map(3, walled=True), ref.random_rooms_map(4, walled=False)]


def test_route_parity_synthetic_maps():
    for idx, (free, start) in enumerate(synthetic_graph_maps()):
        _, hops = run_route(free, start, DENSE, f"synthetic {idx}", n_steps=10)
        assert hops >= 5, f"synthetic {idx}: route ended after {hops} hops"
    # the documented 4 m lattice on the small map (short routes: few nodes)
    for seed in (0, 2):
        run_route(*ref.random_rooms_map(seed, walled=seed == 0), SMALL, f"small {seed}")


def test_route_parity_generated_map():
    from dare_jax.maps.generator import generate_maps  # an import error fails the test
    free, starts = generate_maps(jax.random.PRNGKey(3), 1, FULL)
    free, start = np.asarray(free[0]), np.asarray(starts[0])
    _, hops = run_route(free, start, FULL, "generated 0", n_steps=5)
    assert hops >= 5


# ---------------------------------------------------------------------------------------
# padding invariance, tiny padding, refusals
# ---------------------------------------------------------------------------------------
def _mid_route_state(cfg, free, start, n):
    states, _ = run_route(free, start, cfg, "setup", n_steps=n)
    return states[-1]


def test_padding_invariance_of_utility():
    free, start = ref.random_rooms_map(4, walled=False)
    state = _mid_route_state(DENSE, free, start, 3)
    assert not bool(state.graph.frontiers.overflow)
    assert int(state.graph.utility.sum()) > 0
    big = dataclasses.replace(DENSE, max_frontiers=DENSE.max_frontiers * 3)
    g_big = jitted(big)[2](state.belief, state.start, state.node, state.visited)
    g = jitted(DENSE)[2](state.belief, state.start, state.node, state.visited)
    np.testing.assert_array_equal(np.asarray(g.utility), np.asarray(state.graph.utility))
    np.testing.assert_array_equal(np.asarray(g_big.utility), np.asarray(g.utility))
    np.testing.assert_array_equal(np.asarray(g_big.edges), np.asarray(g.edges))
    np.testing.assert_array_equal(np.asarray(g_big.dist), np.asarray(g.dist))
    np.testing.assert_array_equal(np.asarray(g_big.guidepost), np.asarray(g.guidepost))
    assert int(g_big.frontiers.count) == int(g.frontiers.count)


def test_batched_utility_counts_match_one_map_at_a_time():
    """Under vmap the utility lists the real points of all maps together (a batching rule);
    the counts equal those of each map on its own: maps with many, few and no frontier
    points, an overflowing list, starts on every lattice phase, nested vmap, and an argument
    that is not batched."""
    from dare_jax.belief.frontiers import frontiers
    from dare_jax.graph.utility import observed_counts
    cfg = small_config(max_frontiers=24)
    rng = np.random.default_rng(3)
    beliefs, starts, valids = [], [], []
    for t in range(8):
        p_unknown = [0.0, 0.05, 0.2, 0.4, 0.6, 0.3, 1.0, 0.1][t]
        u = rng.random((cfg.map_h, cfg.map_w))
        belief = np.where(u < p_unknown, ref.UNKNOWN, np.where(u < p_unknown + 0.05, ref.OCCUPIED, ref.FREE))
        beliefs.append(belief.astype(np.int8))
        starts.append([rng.integers(cfg.map_w), rng.integers(cfg.map_h)])
        valids.append(rng.random(cfg.n_nodes) < 0.8)
    belief, start, valid = (jnp.asarray(np.array(a)) for a in (beliefs, starts, valids))
    start = start.astype(jnp.int32)
    fr = jax.vmap(lambda b, s: frontiers(b, s, cfg))(belief, start)
    counts = np.asarray(fr.count)
    assert counts.min() == 0 and counts.max() > cfg.max_frontiers and len(set(counts.tolist())) > 4
    one = jax.jit(lambda b, f, s, v: observed_counts(b, f, s, v, cfg))
    want = np.stack([np.asarray(one(belief[i], jax.tree_util.tree_map(lambda x: x[i], fr), start[i], valid[i]))
                     for i in range(8)])
    assert want.sum() > 0
    batched = jax.jit(jax.vmap(lambda b, f, s, v: observed_counts(b, f, s, v, cfg)))
    np.testing.assert_array_equal(np.asarray(batched(belief, fr, start, valid)), want)
    nested = jax.jit(jax.vmap(jax.vmap(lambda b, f, s, v: observed_counts(b, f, s, v, cfg))))
    split = jax.tree_util.tree_map(lambda x: x.reshape((2, 4) + x.shape[1:]), (belief, fr, start, valid))
    np.testing.assert_array_equal(np.asarray(nested(*split)).reshape(want.shape), want)
    # one validity mask for all maps (not batched)
    shared = jax.jit(jax.vmap(lambda b, f, s: observed_counts(b, f, s, valid[0], cfg)))
    want0 = np.stack([np.asarray(one(belief[i], jax.tree_util.tree_map(lambda x: x[i], fr), start[i], valid[0]))
                      for i in range(8)])
    np.testing.assert_array_equal(np.asarray(shared(belief, fr, start)), want0)


def test_pair_compaction_is_nonzero():
    """The utility's list of live pairs equals ``jnp.nonzero`` (none, some, all live)."""
    from dare_jax.graph.utility import _compact
    rng = np.random.default_rng(0)
    for s, p, frac in [(300, 52, 0.27), (7, 52, 0.0), (5, 52, 1.0), (40, 13, 0.5)]:
        ok = jnp.asarray(rng.random((s, p)) < frac)
        size = -(-(s * p) // 512) * 512
        np.testing.assert_array_equal(np.asarray(jax.jit(_compact, static_argnums=1)(ok, size)),
                                      np.asarray(jnp.nonzero(ok.reshape(-1), size=size, fill_value=0)[0]))


def test_truncated_frontiers_match_reference():
    """With a tiny padding the utility counts only the first points (voxel row-major)."""
    free = np.ones((60, 60), bool)
    start = np.array([30, 30], np.int32)
    tiny = small_config(max_frontiers=5)
    from dare_jax.belief.sensor import sense

    belief = jax.jit(functools.partial(sense, cfg=tiny))(
        jnp.full((60, 60), ref.UNKNOWN, jnp.int8), jnp.asarray(free), jnp.asarray(start))
    node = lattice.cell_to_node(jnp.asarray(start), jnp.asarray(start), tiny)[0]
    visited = jnp.zeros(tiny.n_nodes, bool).at[node].set(True)
    g = jitted(tiny)[2](belief, jnp.asarray(start), node, visited)
    assert bool(g.frontiers.overflow)
    compare_graph(g, np.asarray(belief), start, int(node), {int(node)}, tiny, "tiny padding")


def test_step_refuses_non_edge_target():
    cfg = DENSE
    free, start = ref.random_rooms_map(3, walled=True)
    state = _mid_route_state(cfg, free, start, 2)
    step = jitted(cfg)[1]
    nbr = lattice.neighbour_table(cfg)[0]
    robot = int(state.node)
    edge_targets = set(nbr[robot, np.nonzero(np.asarray(state.graph.edges[robot]))[0]].tolist())
    valid = np.nonzero(np.asarray(state.graph.valid))[0].tolist()
    far_valid = [n for n in valid if n not in edge_targets]
    invalid_nbr = [int(nbr[robot, k]) for k in range(cfg.n_neighbours)
                   if lattice.neighbour_table(cfg)[1][robot, k]
                   and int(nbr[robot, k]) not in edge_targets]
    targets = far_valid[:2] + invalid_nbr[:2] + [-1, cfg.n_nodes]
    assert far_valid and invalid_nbr
    for target in targets:
        new, ok = step(state, jnp.int32(target))
        assert not bool(ok), target
        assert int(new.refused) == int(state.refused) + 1, target
        same = new.replace(refused=state.refused)
        leaves_a, tree_a = jax.tree_util.tree_flatten(same)
        leaves_b, tree_b = jax.tree_util.tree_flatten(state)
        assert tree_a == tree_b
        for a, b in zip(leaves_a, leaves_b):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=f"target {target}")
    # a real edge is accepted from the same state
    hop = sorted(edge_targets - {robot})[0]
    new, ok = step(state, jnp.int32(hop))
    assert bool(ok) and int(new.node) == hop and int(new.refused) == int(state.refused)


def test_bit_rows_shift_pack_unpack():
    """The edge table's bit-row helpers against NumPy, over one- and three-word rows and
    shifts of either sign, within a word and across words."""
    from dare_jax.belief.bitrows import pack_bits, shift_bits, unpack_bits
    rng = np.random.default_rng(1)
    for m in (5, 25, 32, 70):
        bits = rng.random((3, m)) < 0.5
        words = pack_bits(jnp.asarray(bits))
        np.testing.assert_array_equal(np.asarray(unpack_bits(words, m)), bits)
        for a in (-40, -33, -32, -31, -3, -1, 0, 1, 2, 31, 32, 33, 40):
            want = np.zeros_like(bits)
            for j in range(m):
                if 0 <= j + a < m:
                    want[:, j] = bits[:, j + a]
            got = np.asarray(unpack_bits(shift_bits(words, a), m))
            np.testing.assert_array_equal(got, want, err_msg=f"m={m} a={a}")


def test_graph_parity_random_beliefs():
    """Arbitrary beliefs (not produced by the sensor): unknown and occupied speckle, map
    sizes that are not multiples of the lattice, starts anywhere, random visited sets."""
    rng = np.random.default_rng(0)
    cfgs = [small_config(map_h=57, map_w=63),
            small_config(node_resolution=2.0, map_h=41, map_w=70, max_frontiers=16),
            # a lattice row of 35 columns: the edge bit rows take two words
            small_config(node_resolution=2.0, map_h=23, map_w=171, max_frontiers=32)]
    for cfg in cfgs:
        build = jitted(cfg)[2]
        for t in range(8):
            p_unknown, p_occ = rng.uniform(0, 0.5), rng.uniform(0, 0.15)
            u = rng.random((cfg.map_h, cfg.map_w))
            belief = np.where(u < p_unknown, ref.UNKNOWN,
                              np.where(u < p_unknown + p_occ, ref.OCCUPIED, ref.FREE)).astype(np.int8)
            start = np.array([rng.integers(cfg.map_w), rng.integers(cfg.map_h)], np.int32)
            belief[start[1], start[0]] = ref.FREE
            robot = int(lattice.cell_to_node(jnp.asarray(start), jnp.asarray(start), cfg)[0])
            visited = set(rng.choice(cfg.n_nodes, 3).tolist()) | {robot}
            vmask = np.zeros(cfg.n_nodes, bool)
            vmask[list(visited)] = True
            g = build(jnp.asarray(belief), jnp.asarray(start), jnp.int32(robot), jnp.asarray(vmask))
            compare_graph(g, belief, start, robot, visited, cfg,
                          f"random belief {cfg.map_h}x{cfg.map_w} #{t} start {tuple(start)}")


def test_vmapped_reset_and_step_match_single():
    cfg = DENSE
    maps = synthetic_graph_maps() + [ref.random_rooms_map(5, walled=True)]
    frees = jnp.asarray(np.stack([f for f, _ in maps]))
    starts = jnp.asarray(np.stack([s for _, s in maps]))
    keys = jax.random.split(jax.random.PRNGKey(1), len(maps))
    reset, step, _ = jitted(cfg)
    vreset = jax.jit(jax.vmap(functools.partial(env_mod.reset, cfg=cfg)))
    vstep = jax.jit(jax.vmap(functools.partial(env_mod.step, cfg=cfg)))
    batch = vreset(keys, frees, starts)
    singles = [reset(keys[b], frees[b], starts[b]) for b in range(len(maps))]
    nbr = lattice.neighbour_table(cfg)[0]
    for t in range(3):
        # target: the library's own first hop toward its guidepost target (or stay),
        # and on the second step a refused slot for map 0
        targets = []
        for b, s in enumerate(singles):
            guide = np.asarray(s.graph.guidepost)
            cand = [int(n) for n in nbr[int(s.node)][np.asarray(s.graph.edges[s.node])]
                    if guide[n] and n != int(s.node)]
            targets.append(cand[0] if cand else int(s.node))
        if t == 1:
            targets[0] = -1
        tg = jnp.asarray(targets, jnp.int32)
        batch, oks = vstep(batch, tg)
        outs = [step(s, tg[b]) for b, s in enumerate(singles)]
        singles = [o[0] for o in outs]
        for b in range(len(maps)):
            assert bool(oks[b]) == bool(outs[b][1]), (t, b)
            one = jax.tree_util.tree_map(lambda x: x[b], batch)
            for a, c in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(singles[b])):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(c), err_msg=f"step {t} map {b}")
