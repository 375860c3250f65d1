"""The NumPy-only onboard planner (``dare_jax.onboard``) against the JAX/Flax code.

Weights: the ``test`` preset, initialised and then perturbed (so biases and LayerNorm
scales are not trivially 0 / 1), exported with ``export_params``. Graphs come from JAX
rollouts on small generated maps (``tests/helpers.TINY``) that follow the guidepost.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from helpers import TINY, tiny_maps  # noqa: E402

from dare_jax.core.actions import decode_actions  # noqa: E402
from dare_jax.core.config import EnvConfig  # noqa: E402
from dare_jax.core.features import lattice_node_features as node_features  # noqa: E402
from dare_jax.core.model_config import preset  # noqa: E402
from dare_jax.core.weights import read_weights, unflatten  # noqa: E402
from dare_jax.data.synthetic import synthetic_episode  # noqa: E402
from dare_jax.env import env as E  # noqa: E402
from dare_jax.graph.observation import observe  # noqa: E402
from dare_jax.model.diffusion import ddim_sample as jax_ddim  # noqa: E402
from dare_jax.model.export import export_params  # noqa: E402
from dare_jax.model.graph_batch import lattice_graph  # noqa: E402
from dare_jax.model.policy import DarePolicy, fresh_params  # noqa: E402
from dare_jax.onboard import model as M  # noqa: E402
from dare_jax.onboard.graph import GraphSettings, build_graph  # noqa: E402
from dare_jax.onboard.planner import OnboardError, OnboardPlanner, OnboardWeightsError  # noqa: E402

MC, _ = preset("test")
TOL = 1e-4


# ---- fixtures ----------------------------------------------------------------------------------

def make_params(mc, cfg: EnvConfig, seed: int = 0):
    params = fresh_params(mc, cfg, seed)
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(
        lambda p: jnp.asarray(np.asarray(p) + 0.05 * rng.standard_normal(p.shape).astype(np.float32)), params)


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    params = make_params(MC, TINY)
    path = export_params(params, MC, TINY, tmp_path_factory.mktemp("onboard") / "test.npz")
    arrays, manifest = read_weights(path)
    return path, params, M.Policy(unflatten(arrays), MC, manifest["schedule"]["alphas_cumprod"])


@pytest.fixture(scope="module")
def head_weights(tmp_path_factory):
    """Weights of a model with the hop head (``ModelConfig.hop_loss``), as ``weights``."""
    mc = dataclasses.replace(MC, hop_loss=0.1)
    params = make_params(mc, TINY)
    path = export_params(params, mc, TINY, tmp_path_factory.mktemp("onboard") / "head.npz")
    arrays, manifest = read_weights(path)
    return path, params, M.Policy(unflatten(arrays), mc, manifest["schedule"]["alphas_cumprod"])


def settings_of(cfg: EnvConfig) -> GraphSettings:
    return GraphSettings(node_cells=cfg.node_cells, cell_size=cfg.cell_size, utility_cells=cfg.utility_cells,
                         voxel_cells=cfg.voxel_cells, min_utility=cfg.min_utility,
                         neighbour_radius=cfg.neighbour_radius, max_frontiers=cfg.max_frontiers)


@functools.lru_cache(maxsize=None)
def env_fns(cfg: EnvConfig):
    return jax.jit(functools.partial(E.reset, cfg=cfg)), jax.jit(functools.partial(E.step, cfg=cfg))


def to_grid(belief: np.ndarray) -> np.ndarray:
    """Simulator belief (-1/0/1) -> OccupancyGrid values (-1/0/100)."""
    return np.where(belief == 1, 100, belief).astype(np.int8)


def slots_of(g, start, cfg: EnvConfig) -> np.ndarray:
    """JAX lattice slot of each onboard row (lattice anchored at the start cell)."""
    k = cfg.node_cells
    return (g.ij[:, 0] + int(start[1]) // k) * cfg.lattice_w + g.ij[:, 1] + int(start[0]) // k


def guidepost_rollout(free, start, cfg: EnvConfig, steps: int):
    """JAX states along the route that hops to the next guidepost node."""
    reset, step = env_fns(cfg)
    state = reset(jax.random.key(0), jnp.asarray(free), jnp.asarray(start, jnp.int32))
    out = [state]
    for _ in range(steps):
        g = state.graph
        guide, dist, pred = np.asarray(g.guidepost), np.asarray(g.dist), np.asarray(g.pred)
        if not guide.any():
            break
        on = np.flatnonzero(guide)
        node = int(on[np.argmax(dist[on])])
        while int(pred[node]) != int(state.node):
            node = int(pred[node])
        state, ok = step(state, jnp.int32(node))
        assert bool(ok)
        out.append(state)
    return out


def jax_feature(params, o, cfg):
    g = lattice_graph(o.node_features, o.node_mask, o.edge_mask, o.robot, cfg)
    return np.asarray(DarePolicy(MC).apply({"params": params}, g, method=DarePolicy.encode))[0]


# ---- NumPy only ---------------------------------------------------------------------------------

def test_import_and_plan_without_jax(weights, tmp_path):
    path = weights[0]
    free, start = tiny_maps(2, 0)
    belief = np.full(free[0].shape, -1, np.int8)
    y, x = int(start[0][1]), int(start[0][0])
    belief[max(y - 12, 0):y + 12, max(x - 12, 0):x + 12] = np.where(free[0], 0, 100)[max(y - 12, 0):y + 12,
                                                                                     max(x - 12, 0):x + 12]
    np.save(tmp_path / "grid.npy", belief)
    script = textwrap.dedent(f"""
        import sys
        BLOCKED = ("jax", "jaxlib", "flax", "optax", "orbax", "chex", "scipy")
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError(f"blocked import of {{name}}")
                return None
        sys.meta_path.insert(0, Block())
        import numpy as np
        from dare_jax.onboard.planner import OnboardPlanner
        p = OnboardPlanner.from_file({str(path)!r}, seed=1)
        grid = np.load({str(tmp_path / "grid.npy")!r})
        wp = p.plan(grid, 0.4, (-{x} * 0.4, -{y} * 0.4), (0.2, 0.2))
        wp2 = p.plan(grid, 0.4, (-{x} * 0.4, -{y} * 0.4), (0.2, 0.2))
        assert wp.shape == (7, 2) and np.isfinite(wp).all()
        bad = [m for m in sys.modules if m.split(".")[0] in BLOCKED]
        assert not bad, bad
        print("ok", wp[0].tolist())
    """)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.startswith("ok")


def test_erf_and_gelu():
    x = np.linspace(-7, 7, 200_001)
    want = np.array([math.erf(v) for v in x])
    assert np.abs(M.erf(x) - want).max() < 1e-7
    xf = np.linspace(-12, 12, 100_001).astype(np.float32)
    want_g = np.asarray(jax.nn.gelu(jnp.asarray(xf), approximate=False))
    exact = xf.astype(np.float64) * np.array([0.5 * math.erfc(-v / math.sqrt(2)) for v in xf.astype(np.float64)])
    assert np.abs(M.gelu(xf) - exact).max() < 1e-6
    assert np.abs(M.gelu(xf) - want_g).max() < 1e-6
    want_m = np.asarray(xf * jnp.tanh(jax.nn.softplus(jnp.asarray(xf))))
    np.testing.assert_allclose(M.mish(xf), want_m, rtol=1e-6, atol=1e-7)


# ---- model parity ---------------------------------------------------------------------------------

def test_encoder_noise_and_sampler_parity(weights):
    _, params, pol = weights
    cfg = TINY
    ep = synthetic_episode(cfg, 3, steps=30, seed=2, nodes=(20, 60))
    model = DarePolicy(MC)
    worst_f = 0.0
    for t in (0, 12, 29):
        v = ep["valid"][t]
        feats = node_features(v, ep["utility"][t], ep["guidepost"][t], ep["robot"][t], cfg)
        g = lattice_graph(jnp.asarray(feats), jnp.asarray(v), jnp.asarray(ep["edges"][t]),
                          jnp.asarray(ep["robot"][t]), cfg)
        want = np.asarray(model.apply({"params": params}, g, method=DarePolicy.encode))[0]
        idx = np.flatnonzero(v)
        lat_nbr = np.asarray(g.nbr)[idx]  # lattice slots; "none" is any index >= N
        row = np.full(max(cfg.n_nodes, int(lat_nbr.max())) + 1, idx.shape[0])
        row[idx] = np.arange(idx.shape[0])
        nbr = row[lat_nbr]
        got = pol.encoder(feats[idx], nbr, np.asarray(g.edge)[idx], row[int(ep["robot"][t])])
        worst_f = max(worst_f, float(np.abs(got - want).max()))
    assert worst_f < TOL, worst_f
    rng = np.random.default_rng(0)
    cond = rng.standard_normal((MC.obs_horizon, MC.d_model)).astype(np.float32)
    worst_e = 0.0
    for k in (0, 3, 11, MC.diffusion_steps - 1):
        x = rng.standard_normal((MC.pred_horizon, MC.action_dim)).astype(np.float32)
        want = np.asarray(model.apply({"params": params}, jnp.asarray(x)[None], jnp.full((1,), k, jnp.int32),
                                      jnp.asarray(cond)[None], method=DarePolicy.predict_noise))[0]
        got = pol.noise.eps(x, k, pol.noise.prepare(cond, [k]))
        worst_e = max(worst_e, float(np.abs(got - want).max()))
    assert worst_e < TOL, worst_e
    # DDIM from identical noise: same samples, same decoded hops
    shape = (1, MC.pred_horizon, MC.action_dim)
    for s in range(4):
        x0 = rng.standard_normal(shape).astype(np.float32)

        def eps_fn(x, k):
            return model.apply({"params": params}, x, jnp.full((1,), k, jnp.int32), jnp.asarray(cond)[None],
                               method=DarePolicy.predict_noise)

        want = np.asarray(jax_ddim(eps_fn, jax.random.key(s), shape, MC.diffusion_steps, MC.ddim_steps,
                                   x_init=jnp.asarray(x0)))[0]
        got = pol.sample(cond, noise=x0)
        assert np.abs(got - want).max() < TOL
        np.testing.assert_array_equal(decode_actions(got, 2), decode_actions(want, 2))


def test_ddim_x_init_is_backward_compatible():
    def eps_fn(x, k):
        return 0.1 * x

    key = jax.random.key(3)
    shape = (1, 8, 10)
    a = jax_ddim(eps_fn, key, shape, 20, 5)
    k0, _ = jax.random.split(key)
    b = jax_ddim(eps_fn, key, shape, 20, 5, x_init=jax.random.normal(k0, shape, jnp.float32))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


# ---- graph parity ---------------------------------------------------------------------------------

def compare(states, free, start, cfg, params=None, pol=None):
    s = settings_of(cfg)
    visited = set()
    worst = 0.0
    for i, state in enumerate(states):
        g = state.graph
        cell = np.asarray(g.cells)[int(state.node)]
        og = build_graph(np.asarray(state.belief), start, cell, visited, s)
        visited.add(tuple(int(v) for v in og.ij[og.robot]))
        slot = slots_of(og, start, cfg)
        label = f"step {i}"
        assert sorted(slot.tolist()) == np.flatnonzero(np.asarray(g.valid)).tolist(), label
        np.testing.assert_array_equal(np.asarray(g.cells)[slot], og.cells, label)
        assert slot[og.robot] == int(state.node), label
        np.testing.assert_array_equal(np.asarray(g.edges)[slot], og.edge, label)
        np.testing.assert_array_equal(np.asarray(g.utility)[slot], og.utility, label)
        np.testing.assert_array_equal(np.asarray(g.guidepost)[slot], og.guidepost, label)
        assert np.abs(np.asarray(g.dist)[slot] - og.dist).max() < 1e-3, label
        assert og.n_frontiers == int(g.frontiers.count), label
        o = observe(g, cfg)
        np.testing.assert_array_equal(np.asarray(o.node_features)[slot], og.features, label)  # one formula
        if pol is not None:
            got = pol.encoder(og.features, og.nbr, og.edge, og.robot)
            worst = max(worst, float(np.abs(got - jax_feature(params, o, cfg)).max()))
    return worst


def test_graph_and_features_match_jax_rollout(weights):
    _, params, pol = weights
    free, start = tiny_maps(2, 0)
    worst = 0.0
    for m in range(2):
        states = guidepost_rollout(free[m], start[m], TINY, 8)
        assert len(states) >= 6
        worst = max(worst, compare(states, free[m], start[m], TINY, params, pol))
    assert worst < TOL, worst


def other_resolution(cell: float, node: float) -> EnvConfig:
    """A 40 m world at another cell size / node spacing (one config, so one compiled reset and
    step, for the graph and the planner tests of that resolution)."""
    return EnvConfig(cell_size=cell, node_resolution=node, map_h=100, map_w=100, sensor_range=8.0,
                     n_rays=360, utility_range=6.4, frontier_voxel=1.6 if cell == 0.4 else 0.8,
                     max_frontiers=256)


@pytest.mark.parametrize("cell,node", [(0.4, 2.8), (0.2, 1.6)])
def test_graph_matches_jax_other_resolutions(cell, node):
    cfg = other_resolution(cell, node)
    free, start = tiny_maps(2, 0)
    states = guidepost_rollout(free[1], start[1], cfg, 5)
    assert len(states) >= 3
    compare(states, free[1], start[1], cfg)


def test_line_of_sight_table_matches_a_walk_of_each_segment():
    """``_clear`` (8-cell words, int32 cells) against testing every cell of each segment in
    Python; the mirrored slots' segments against their opposite's."""
    from dare_jax.core.lines import line_cells
    from dare_jax.onboard import graph as G

    rng = np.random.default_rng(3)
    for node_cells, util_cells in ((10, 40.0), (7, 16.0), (4, 9.5)):
        s = GraphSettings(node_cells=node_cells, cell_size=0.4, utility_cells=util_cells, voxel_cells=4)
        off, (edge_segs, slots), _, util, _ = G.static_tables(s)
        k, kk = node_cells, off.shape[0]
        for o in slots["mirrored"]:
            dj, di = (int(v) for v in off[o])
            mine = sorted(map(tuple, line_cells(0, 0, dj * k, di * k)[1:-1]))
            theirs = sorted((x + dj * k, y + di * k) for x, y in line_cells(0, 0, -dj * k, -di * k)[1:-1])
            assert mine == theirs and o < kk - 1 - o
        assert set(slots["tested"]) | set(slots["mirrored"]) == set(range(kk))
        for o, (dj, di) in enumerate(off.tolist()):  # each edge row: its line's cells, then padding
            want = [y * 101 + x for x, y in line_cells(0, 0, dj * k, di * k)[1:-1]]
            row = edge_segs.flat(101)[o]
            assert row[:len(want)].tolist() == want and not row[len(want):].any()
        table = util["segs"]
        h, w = 90, 97
        free = rng.random((h, w)) < 0.85
        seg = rng.integers(0, len(table), 400)
        base = rng.integers(0, h * w, 400)
        got = G._clear(free.reshape(-1), base, seg, table, w)
        # the same segment walked cell by cell (offsets dy * w + dx from the base, clipped to the grid)
        walk = []
        for b, sg in zip(base.tolist(), seg.tolist()):
            offs = table.flat(w)[sg]
            walk.append(all(free.reshape(-1)[min(max(b + int(o), 0), h * w - 1)] for o in offs))
        np.testing.assert_array_equal(got, np.array(walk))
        # every segment's own cells are a prefix of its row, the rest the base cell (offset 0)
        for sg in rng.integers(0, len(table), 50).tolist():
            row = table.flat(w)[sg]
            n = int(np.count_nonzero(row))
            assert not row[n:].any() and table.width % 8 == 0
    b = rng.random((37, 24)) < 0.9
    np.testing.assert_array_equal(G._rows_all(b), b.all(1))
    assert G._rows_all(np.zeros((5, 0), bool)).all()


# ---- the planner ----------------------------------------------------------------------------------

@pytest.mark.parametrize("votes,temperature,hot_after,pick", [(1, 1.0, 0, "majority"), (3, 0.5, 0, "majority"),
                                                             (1, 0.0, 2, "majority"), (5, 1.0, 0, "head"),
                                                             (5, 0.3, 2, "head-escape")])
def test_planner_matches_jax_dare_planner(weights, head_weights, votes, temperature, hot_after, pick):
    """Same noise as the JAX planner's key stream -> the same hop, step after step (with
    ``votes`` samples per plan, the same majority, or the same choice of the hop head, and
    the same path; with a temperature, the same scaled initial noise, and temperature 1 on
    the same revisits; with ``pick`` "head-escape", the head's choice on a node's first
    visits and the majority's from its ``hot_after``-th)."""
    from dare_jax.model.planner import make_dare

    path, params, policy = weights if pick == "majority" else head_weights
    mc = policy.mc
    cfg = TINY
    free, start = tiny_maps(2, 0)
    reset, step = env_fns(cfg)
    dare = make_dare(mc, cfg, votes=votes, temperature=temperature, hot_after=hot_after, pick=pick)
    act = jax.jit(dare.act)
    state = reset(jax.random.key(1), jnp.asarray(free[0]), jnp.asarray(start[0], jnp.int32))
    ps = dare.init(jax.random.key(5), state, params)
    planner = OnboardPlanner.from_file(path, seed=0, max_frontiers=cfg.max_frontiers, votes=votes,
                                       temperature=temperature, hot_after=hot_after, pick=pick)
    res = cfg.cell_size
    origin = -np.asarray(start[0], np.float64) * res
    fallbacks = head_not_majority = hot_steps = 0
    for t in range(6):
        _, k_s = jax.random.split(ps.key)
        k0, _ = jax.random.split(k_s)
        shape = (votes, mc.pred_horizon, mc.action_dim)
        if temperature == 1.0:
            noise = np.asarray(jax.random.normal(k0, shape, jnp.float32))
        else:  # model.planner: x_T = temperature * N(0, I) from its own fold of the key (both scale it)
            noise = np.asarray(jax.random.normal(jax.random.fold_in(k_s, 1), shape, jnp.float32))
        robot_cell = np.asarray(state.graph.cells)[int(state.node)]
        wp = planner.plan(to_grid(np.asarray(state.belief)), res, origin, origin + (robot_cell + 0.5) * res,
                          noise=noise)
        target, ps, plan = act(ps, state, params)
        cells = np.floor((wp - origin) / res).astype(int)
        got_slot = (cells[0, 1] // cfg.node_cells) * cfg.lattice_w + cells[0, 0] // cfg.node_cells
        assert got_slot == int(target), f"step {t}"
        plan = np.asarray(plan)
        ok = plan >= 0
        jcells = np.asarray(state.graph.cells)[plan[ok][: mc.pred_horizon]]
        np.testing.assert_array_equal(cells[: jcells.shape[0]], jcells)
        fallbacks += planner.last["fallback"]
        g = planner.last["graph"]
        hot = pick == "head-escape" and planner.visits[tuple(int(v) for v in g.ij[g.robot])] >= hot_after
        if hot:  # the driven hop is the majority's: the earliest of the most chosen
            ks = planner.last["sample_hops"]
            assert planner.last["hops"][0] == max(ks, key=ks.count)
            hot_steps += 1
        elif pick != "majority":  # the driven hop is the samples' hop the head scores highest
            ks = planner.last["sample_hops"]
            logits = planner.policy.hop_logits(planner.last["belief_feature"])
            assert logits[planner.last["hops"][0]] == max(logits[k] for k in ks)
            head_not_majority += max(ks, key=ks.count) != planner.last["hops"][0]
        state, accepted = step(state, target)
        assert bool(accepted)
    assert fallbacks == int(ps.fallbacks)
    assert sorted(planner.visits.values()) == sorted(v for v in np.asarray(ps.visits).tolist() if v)
    assert not hot_after or max(planner.visits.values()) >= hot_after  # the hot branch ran
    assert pick != "head" or head_not_majority  # the head overruled the majority at least once
    assert pick != "head-escape" or 0 < hot_steps < 6  # both the head and the majority chose


def sim_grid(free, start, cfg, steps=0):
    reset, step = env_fns(cfg)
    state = reset(jax.random.key(0), jnp.asarray(free), jnp.asarray(start, jnp.int32))
    return to_grid(np.asarray(state.belief)), np.asarray(state.graph.cells)[int(state.node)]


def test_occupancy_to_belief_reads_every_value_by_the_thresholds():
    """Every int8 value (the fast byte path) and wider integers (the comparison path) map to
    -1 unknown / 0 free (0..free) / 1 occupied (>= occupied), for several thresholds."""
    from dare_jax.onboard.planner import occupancy_to_belief

    values = np.arange(-128, 128)
    for free, occ in ((25, 65), (0, 1), (0, 100), (50, 51), (99, 100)):
        want = np.where((values >= 0) & (values <= free), 0, np.where(values >= occ, 1, -1))
        for grid in (values.astype(np.int8).reshape(16, 16), values.astype(np.int8).reshape(16, 16)[:, ::3],
                     (values * 2).astype(np.int16).reshape(16, 16) // 2):
            got = occupancy_to_belief(grid, free, occ)
            assert got.dtype == np.int8 and got.shape == grid.shape
            np.testing.assert_array_equal(got, want.reshape(16, 16)[:, : grid.shape[1]] if grid.shape[1] == 16
                                          else want.reshape(16, 16)[:, ::3])


def test_planner_world_frame_anchor_and_state(weights):
    path = weights[0]
    free, start = tiny_maps(2, 0)
    grid, cell = sim_grid(free[1], start[1], TINY)
    res = 0.4
    origin = np.array([3.0, -7.2])
    pose = origin + (cell + [0.3, 0.8]) * res  # anywhere inside the robot's cell
    noise = np.random.default_rng(0).standard_normal((MC.pred_horizon, MC.action_dim)).astype(np.float32)
    p = OnboardPlanner.from_file(path)
    wp = p.plan(grid, res, origin, pose, noise=noise)
    assert p.last["graph"].ij[p.last["graph"].robot].tolist() == [0, 0]
    first = wp[0]
    d = np.abs(first - (origin + (cell + 0.5) * res)) / (TINY.node_resolution)
    assert np.allclose(d, np.round(d), atol=1e-9) and d.max() <= 2 + 1e-9
    # the map grows by 7 unknown columns / 13 rows at its low corner: same plan in the world frame
    q = OnboardPlanner.from_file(path)
    big = np.full((grid.shape[0] + 13, grid.shape[1] + 7), -1, np.int8)
    big[13:, 7:] = grid
    wq = q.plan(big, res, origin - [7 * res, 13 * res], pose, noise=noise)
    np.testing.assert_allclose(wq, wp, atol=1e-9)
    # state: the second call conditions on the first call's feature; reset forgets it
    f1 = p.last["belief_feature"]
    p.plan(grid, res, origin, pose, noise=noise)
    assert p.prev_feature is not None and len(p.visited) == 1
    p.reset()
    assert p.prev_feature is None and p.anchor is None and not p.visited
    wr = p.plan(grid, res, origin, pose, noise=noise)
    np.testing.assert_allclose(wr, wp)
    np.testing.assert_allclose(p.last["belief_feature"], f1)
    # a sampling seed reproduces the plan
    a = OnboardPlanner.from_file(path, seed=7).plan(grid, res, origin, pose)
    b = OnboardPlanner.from_file(path, seed=7).plan(grid, res, origin, pose)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("cell,node", [(0.4, 2.8), (0.2, 1.6)])
def test_planner_other_resolutions(weights, cell, node):
    path = weights[0]
    cfg = other_resolution(cell, node)  # the simulator only makes the belief grid here
    free, start = tiny_maps(2, 0)
    grid, rc = sim_grid(free[0], start[0], cfg)
    p = OnboardPlanner.from_file(path, node_resolution=node, sensor_range=8.0)
    origin = np.zeros(2)
    wp = p.plan(grid, cell, origin, (rc + 0.5) * cell)
    g = p.last["graph"]
    assert g.n > 1 and p.utility_range == pytest.approx(6.4)
    step = (wp[0] - (rc + 0.5) * cell) / node
    k = (int(round(step[1])) + 2) * 5 + int(round(step[0])) + 2
    assert g.edge[g.robot, k]


def test_bad_input(weights, tmp_path):
    path = weights[0]
    p = OnboardPlanner.from_file(path)
    grid = np.full((40, 50), -1, np.int8)
    grid[10:30, 10:40] = 0
    grid[20, 20] = 100
    grid[0:6, 44:50] = 100
    ok_pose = (6.0, 6.0)

    def bad(match, *args, **kw):
        with pytest.raises(OnboardError, match=match) as e:
            p.plan(*args, **kw)
        assert isinstance(e.value, ValueError)

    bad("no free cell under the robot", grid, 0.4, (0, 0), (1.0, 1.0))
    bad("cell \\(47, 3\\) is occupied", grid, 0.4, (0, 0), (18.9, 1.3))
    bad("outside the grid", grid, 0.4, (0, 0), (30.0, 6.0))
    bad("outside the grid", grid, 0.4, (0, 0), (-0.1, 6.0))
    bad("robot_xy is not finite", grid, 0.4, (0, 0), (np.nan, 6.0))
    bad("origin is not finite", grid, 0.4, (np.inf, 0), ok_pose)
    bad("resolution", grid, float("nan"), (0, 0), ok_pose)
    bad("resolution", grid, -0.4, (0, 0), ok_pose)
    bad("robot_xy must be two numbers", grid, 0.4, (0, 0), (1.0, 2.0, 3.0))
    bad("2-D", grid.reshape(-1), 0.4, (0, 0), ok_pose)
    bad("dtype float32", grid.astype(np.float32), 0.4, (0, 0), ok_pose)
    bad("-1..100", np.where(grid == 100, 120, grid).astype(np.int16), 0.4, (0, 0), ok_pose)
    bad("empty", np.zeros((0, 5), np.int8), 0.4, (0, 0), ok_pose)
    bad("whole number", grid, 0.3, (0, 0), ok_pose)
    p.plan(grid.astype(np.int64), 0.4, (0, 0), ok_pose)  # any integer dtype is fine
    # the occupied cell alone is rescued by the 1-cell search for a free cell
    p.reset()
    p.plan(grid, 0.4, (0, 0), (8.1, 8.1))
    # weights
    with pytest.raises(OnboardWeightsError, match="does not exist"):
        OnboardPlanner.from_file(tmp_path / "missing.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(OnboardWeightsError, match=r"not a readable \.npz weight file \(not a whole zip archive\)$"):
        OnboardPlanner.from_file(tmp_path / "junk.npz")
    (tmp_path / "cut.npz").write_bytes(path.read_bytes()[:4096])  # a zip cut short in a copy
    with pytest.raises(OnboardWeightsError, match="not a readable"):
        OnboardPlanner.from_file(tmp_path / "cut.npz")
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    name = next(k for k in data if k.endswith("kernel"))
    data[name] = data[name] + 1
    np.savez(tmp_path / "tampered.npz", **data)
    with pytest.raises(OnboardWeightsError, match="checksum"):
        OnboardPlanner.from_file(tmp_path / "tampered.npz")
    arrays, manifest = read_weights(path)
    arrays.pop(name)
    with pytest.raises(OnboardWeightsError, match="do not fit"):
        OnboardPlanner(arrays, manifest)
    with pytest.raises(OnboardError, match="threshold"):
        OnboardPlanner.from_file(path, free_threshold=70)
    assert issubclass(OnboardWeightsError, ValueError)
    json.dumps(p.last["timings_ms"])
    assert dataclasses.is_dataclass(p.last["graph"])


def test_planner_temperature_scales_its_drawn_noise(weights):
    """Drawn x_T is temperature * N(0, I): at 0 the plan does not depend on the seed or the
    votes and equals the plan from explicit zero noise; a bad temperature is named."""
    path = weights[0]
    free, start = tiny_maps(2, 0)
    grid, cell = sim_grid(free[1], start[1], TINY)
    res, origin = 0.4, np.zeros(2)
    pose = origin + (cell + 0.5) * res
    cold = [OnboardPlanner.from_file(path, seed=s, votes=v, temperature=0.0).plan(grid, res, origin, pose)
            for s, v in ((0, 1), (1, 1), (2, 3))]
    for wp in cold[1:]:
        np.testing.assert_allclose(wp, cold[0])
    zero = np.zeros((MC.pred_horizon, MC.action_dim), np.float32)
    np.testing.assert_allclose(OnboardPlanner.from_file(path, temperature=0.0).plan(grid, res, origin, pose,
                                                                                    noise=zero), cold[0])
    for bad in (-1.0, float("inf"), "hot"):
        with pytest.raises(OnboardError, match="temperature"):
            OnboardPlanner.from_file(path, temperature=bad)
    with pytest.raises(OnboardError, match="hot_after"):
        OnboardPlanner.from_file(path, hot_after=-2)


# ---- ROS 2 bags: a simulated episode recorded, replayed through the planner --------------------

def record_episode_bag(path: Path, states, res: float, origin_grid: np.ndarray, yaw: float, pose_first: bool = True):
    """A ROS 2 bag of a simulated episode: /map (OccupancyGrid, the belief, its origin turned by
    ``yaw`` in the map frame) and /robot_pose (PoseStamped at the robot's cell centre), 1 s apart."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    c, s = math.cos(yaw), math.sin(yaw)
    turn = np.array([[c, -s], [s, c]])
    q = T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    o = turn @ origin_grid
    poses = []
    with Writer(path, version=9) as w:
        grid_c = w.add_connection("/map", "nav_msgs/msg/OccupancyGrid", typestore=ts)
        pose_c = w.add_connection("/robot_pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        for k, st in enumerate(states):
            t = (k + 1) * 10**9
            hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=k + 1, nanosec=0), frame_id="map")
            grid = to_grid(np.asarray(st.belief))
            info = T["nav_msgs/msg/MapMetaData"](
                map_load_time=hdr.stamp, resolution=res, width=grid.shape[1], height=grid.shape[0],
                origin=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=o[0], y=o[1], z=0.0),
                                                   orientation=q))
            msg = T["nav_msgs/msg/OccupancyGrid"](header=hdr, info=info, data=grid.reshape(-1))
            xy_grid = origin_grid + (np.asarray(st.graph.cells)[int(st.node)] + 0.5) * res
            xy = turn @ xy_grid
            poses.append((grid, xy_grid))
            pose = T["geometry_msgs/msg/PoseStamped"](header=hdr, pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=xy[0], y=xy[1], z=0.0), orientation=q))
            pose_t = t - 10**6 if pose_first else t + 10**6
            w.write(pose_c, pose_t, ts.serialize_cdr(pose, "geometry_msgs/msg/PoseStamped"))
            w.write(grid_c, t, ts.serialize_cdr(msg, "nav_msgs/msg/OccupancyGrid"))
    return poses


def read_paths(path: Path) -> list:
    from rosbags.highlevel import AnyReader

    with AnyReader([path]) as r:
        return [(t, r.deserialize(raw, c.msgtype)) for c, t, raw in r.messages()]


@pytest.mark.parametrize("yaw", [0.0, 0.6])
def test_onboard_replay_of_a_recorded_episode(weights, tmp_path, capsys, yaw):
    """``dare-jax onboard replay``: one Path per grid, at its timestamp, equal to the planner
    called directly on the same grids (turned into the map frame when the origin is)."""
    from dare_jax.cli import main

    path = weights[0]
    free, start = tiny_maps(2, 0)
    states = guidepost_rollout(free[1], start[1], TINY, steps=4)
    res, origin = 0.4, np.array([-3.0, 2.0])
    frames = record_episode_bag(tmp_path / "episode", states, res, origin, yaw)
    out = tmp_path / "plans"
    assert main(["onboard", "replay", str(tmp_path / "episode"), str(out), "--weights", str(path), "--seed", "3"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["grids"] == stats["paths"] == len(states) and stats["skipped_before_pose"] == 0
    assert (stats["grid_topic"], stats["pose_topic"]) == ("/map", "/robot_pose")
    got = read_paths(out)
    direct = OnboardPlanner.from_file(path, seed=3)
    turn = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    for k, ((t, msg), (grid, xy)) in enumerate(zip(got, frames)):
        assert t == (k + 1) * 10**9 and msg.header.frame_id == "map" and msg.header.stamp.sec == k + 1
        want = direct.plan(grid, res, origin, xy) @ turn.T
        xy_msg = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses])
        # within a micrometre: the message's resolution is a float32
        np.testing.assert_allclose(xy_msg[0], turn @ xy, atol=1e-6)
        np.testing.assert_allclose(xy_msg[1:], want, atol=1e-6)
    # the output exists: refused, and nothing is overwritten
    assert main(["onboard", "replay", str(tmp_path / "episode"), str(out), "--weights", str(path)]) == 1
    assert "exists" in capsys.readouterr().err


def test_onboard_replay_bad_bags(weights, tmp_path, capsys):
    from dare_jax.cli import main

    path = weights[0]
    free, start = tiny_maps(2, 0)
    states = guidepost_rollout(free[0], start[0], TINY, steps=1)
    record_episode_bag(tmp_path / "late", states, 0.4, np.zeros(2), 0.0, pose_first=False)
    assert main(["onboard", "replay", str(tmp_path / "late"), str(tmp_path / "o1"), "--weights", str(path)]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["skipped_before_pose"] == 1 and stats["paths"] == len(states) - 1
    for argv, err in (
            ([str(tmp_path / "nope"), str(tmp_path / "o2")], "no such bag"),
            ([str(tmp_path / "late"), str(tmp_path / "o3"), "--grid-topic", "/grid"], "no such topic; it has /map"),
            ([str(tmp_path / "late"), str(tmp_path / "o4"), "--pose-topic", "/map"], "not geometry_msgs/msg/Pose"),
            ([str(tmp_path / "late"), str(tmp_path / "o5"), "--weights", str(tmp_path / "w.npz")], "no such weight")):
        assert main(["onboard", "replay", *argv, *(["--weights", str(path)] if "--weights" not in argv else [])]) == 1
        line = capsys.readouterr().err.strip()
        assert err in line and len(line.splitlines()) == 1, line
        assert not Path(argv[1]).exists()


def test_a_student_with_fewer_layers_is_timed_against_its_preset_budget():
    """``bench onboard`` reads a distilled student (fewer noise-model and/or encoder layers)
    as its teacher's preset, so the preset's ms budget applies; more layers are another size."""
    import dataclasses

    from dare_jax.core.model_config import preset
    from dare_jax.evaluation.onboard_bench import _preset_of

    mc = preset("cpu")[0]
    assert _preset_of(mc) == "cpu"
    assert _preset_of(dataclasses.replace(mc, enc_layers=2, noise_layers=1, ddim_steps=1)) == "cpu"
    assert _preset_of(dataclasses.replace(mc, enc_layers=5)) is None
