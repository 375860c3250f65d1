"""The JAX open-tour solver against brute force and OR-Tools."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dare_jax.planners.setcover import greedy_cover
from dare_jax.planners.tour import ortools_open_tour, solve_open_tour


def _instances(n_inst, v, seed, n_active=None):
    rng = np.random.default_rng(seed)
    d0, d, act = [], [], []
    for _ in range(n_inst):
        pts = rng.uniform(0, 100, (v + 1, 2))
        m = np.linalg.norm(pts[:, None] - pts[None], axis=-1).astype(np.float32)
        d0.append(m[0, 1:])
        d.append(m[1:, 1:])
        k = n_active if n_active is not None else rng.integers(1, v + 1)
        act.append(np.arange(v) < k)
    return np.array(d0), np.array(d), np.array(act)


def _cost(d0, d, order):
    return d0[order[0]] + sum(d[a, b] for a, b in zip(order[:-1], order[1:]))


def test_matches_brute_force_small():
    d0, d, act = _instances(20, 7, 0)
    orders, costs = jax.jit(jax.vmap(solve_open_tour))(jnp.asarray(d0), jnp.asarray(d), jnp.asarray(act))
    for i in range(20):
        k = int(act[i].sum())
        best = min(_cost(d0[i], d[i], p) for p in itertools.permutations(range(k)))
        o = np.asarray(orders[i])
        o = o[o >= 0]
        assert sorted(o.tolist()) == list(range(k))
        assert _cost(d0[i], d[i], o) == pytest.approx(float(costs[i]), rel=1e-5)
        assert float(costs[i]) <= best * 1.0 + 1e-3


def test_within_one_percent_of_ortools():
    d0, d, act = _instances(30, 16, 1)
    solve = jax.jit(jax.vmap(lambda a, b, c: solve_open_tour(a, b, c, 128, restarts=8)))
    _, costs = solve(jnp.asarray(d0), jnp.asarray(d), jnp.asarray(act))
    ratios = []
    for i in range(30):
        k = int(act[i].sum())
        _, c = ortools_open_tour(d0[i, :k], d[i, :k, :k], time_limit_s=0.2)
        ratios.append(float(costs[i]) / c)
    assert np.mean(ratios) <= 1.01, ratios


def test_empty_and_single():
    d0, d, act = _instances(2, 5, 2)
    act[0] = False
    act[1] = np.arange(5) == 3
    orders, costs = jax.vmap(solve_open_tour)(jnp.asarray(d0), jnp.asarray(d), jnp.asarray(act))
    assert (np.asarray(orders[0]) == -1).all() and float(costs[0]) == 0.0
    assert np.asarray(orders[1])[0] == 3 and float(costs[1]) == pytest.approx(d0[1, 3])


def test_greedy_cover_covers_everything():
    rng = np.random.default_rng(0)
    cover = rng.random((12, 40)) < 0.15
    cand = np.ones(12, bool)
    cand[3] = False
    chosen, complete = jax.vmap(lambda k: greedy_cover(k, jnp.asarray(cover), jnp.asarray(cand), 12))(
        jax.random.split(jax.random.PRNGKey(0), 8))
    coverable = (cover & cand[:, None]).any(0)
    for c, ok in zip(np.asarray(chosen), np.asarray(complete)):
        assert ok and not c[3]
        assert ((cover[c].any(0)) == coverable).all()
        # every chosen set element covered something new when chosen: no more than needed
        assert c.sum() <= coverable.sum()


def _reference_improve(tour, count, m, max_iters):
    """The local search written out plainly: every move's terms gathered from ``m`` by the
    tour's nodes (the solver reads them as shifted slices of the matrix in tour order)."""
    tour = np.array(tour)
    n = tour.shape[0]
    for _ in range(max_iters):
        cl = lambda x: min(max(x, 0), n - 1)  # noqa: E731
        cands = []
        best, arg = np.float32(np.inf), None
        for i in range(n):  # 2-opt: reverse tour[i..j]
            for j in range(n):
                if 1 <= i < j <= count:
                    a, b, c, d = tour[cl(i - 1)], tour[i], tour[j], tour[cl(j + 1)]
                    delta = np.float32(np.float32(np.float32(m[a, c] + m[b, d]) - m[a, b]) - m[c, d])
                    if delta < best:
                        best, arg = delta, (i, j)
        keys = np.arange(n, dtype=np.float32)
        if arg is not None:
            keys[arg[0]:arg[1] + 1] = arg[0] + arg[1] - np.arange(arg[0], arg[1] + 1)
        cands.append((best, keys))
        for seg in (1, 2, 3):  # or-opt: move tour[i..e] between tour[j] and tour[j + 1]
            best, arg = np.float32(np.inf), None
            for i in range(n):
                for j in range(n):
                    e = i + seg - 1
                    if not (i >= 1 and e <= count and (j < i - 1 or j > e) and 0 <= j <= count):
                        continue
                    p, s0, s1, q = tour[cl(i - 1)], tour[i], tour[cl(e)], tour[cl(e + 1)]
                    x, y = tour[j], tour[cl(j + 1)]
                    removed = np.float32(np.float32(m[p, s0] + m[s1, q]) - m[p, q])
                    fwd = np.float32(np.float32(np.float32(m[x, s0] + m[s1, y]) - m[x, y]) - removed)
                    rev = np.float32(np.float32(np.float32(m[x, s1] + m[s0, y]) - m[x, y]) - removed)
                    delta, r = (rev, True) if rev < fwd else (fwd, False)
                    if delta < best:
                        best, arg = delta, (i, j, r)
            keys = np.arange(n, dtype=np.float32)
            if arg is not None:
                bi, bj, r = arg
                off = np.arange(seg, dtype=np.float32)
                off = seg - 1 - off if r else off
                keys[bi:bi + seg] = bj + (off + 1) / (seg + 1)
            cands.append((best, keys))
        b = int(np.argmin([c[0] for c in cands]))
        if not cands[b][0] < -1e-4:
            break
        tour = tour[np.argsort(cands[b][1], kind="stable")]
    return tour


@pytest.mark.parametrize("lattice", [False, True])
def test_local_search_equals_the_plain_reference(lattice):
    """The solver's local search takes exactly the moves of the written-out reference, on
    points in general position and on lattice points (many equal distances, so ties)."""
    from dare_jax.planners.tour import augment, improve, nearest_neighbour

    rng = np.random.default_rng(7 + lattice)
    v = 12
    for _ in range(6):
        pts = rng.uniform(0, 60, (v + 1, 2))
        if lattice:
            pts = np.round(pts / 8) * 8
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1).astype(np.float32)
        active = np.arange(v) < rng.integers(2, v + 1)
        m = augment(jnp.asarray(d[0, 1:]), jnp.asarray(d[1:, 1:]), jnp.asarray(active))
        start, count = nearest_neighbour(m, jnp.asarray(active))
        start = jnp.asarray(rng.permutation(np.asarray(start)[1:int(count) + 1]).tolist()
                            + np.asarray(start)[int(count) + 1:].tolist())
        start = jnp.concatenate([jnp.zeros(1, jnp.int32), start.astype(jnp.int32)])
        got = np.asarray(jax.jit(improve, static_argnums=3)(start, count, m, 64))
        want = _reference_improve(np.asarray(start), int(count), np.asarray(m), 64)
        np.testing.assert_array_equal(got, want)
