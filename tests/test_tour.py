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
