"""Shortest open tours in JAX: nearest-neighbour construction, then 2-opt and or-opt.

A tour starts at the robot (index 0 of the augmented distance matrix), visits the active
viewpoints once each and ends anywhere (open). Fixed shapes: V viewpoint slots, of which
``active`` are used; inactive slots sit after a zero-cost sentinel at the tour's end and
no move touches them. Moves are applied by sorting positions on a computed key, so a
whole improvement step is a handful of vector ops (vmap over tries and environments).

OR-Tools (the authors' solver) is available as ``ortools_open_tour`` for checking.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

BIG = 1e6


def augment(d_robot: jax.Array, d: jax.Array, active: jax.Array) -> jax.Array:
    """Matrix [V + 2, V + 2]: 0 = robot, 1..V = viewpoints, V + 1 = end sentinel (0 cost)."""
    v = d.shape[0]
    m = jnp.zeros((v + 2, v + 2), jnp.float32)
    m = m.at[0, 1:v + 1].set(d_robot)
    m = m.at[1:v + 1, 0].set(d_robot)
    m = m.at[1:v + 1, 1:v + 1].set(d)
    act = jnp.concatenate([jnp.ones(1, bool), active, jnp.ones(1, bool)])
    return jnp.where(act[:, None] & act[None, :], m, BIG)


def tour_cost(tour: jax.Array, m: jax.Array, count: jax.Array) -> jax.Array:
    """Cost of the open tour ``tour[0..count]`` (tour[0] = robot)."""
    pos = jnp.arange(tour.shape[0] - 1)
    legs = m[tour[:-1], tour[1:]]
    return jnp.sum(jnp.where(pos < count, legs, 0.0))


def nearest_neighbour(m: jax.Array, active: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Greedy tour from the robot. Returns (tour int32[V + 2], count)."""
    v = active.shape[0]
    count = active.sum().astype(jnp.int32)

    def body(i, carry):
        tour, seen, cur = carry
        cand = jnp.where(seen, jnp.inf, m[cur, 1:v + 1])
        nxt = jnp.argmin(cand) + 1
        use = i < count
        tour = tour.at[i + 1].set(jnp.where(use, nxt, tour[i + 1]))
        seen = seen.at[nxt - 1].set(seen[nxt - 1] | use)
        return tour, seen, jnp.where(use, nxt, cur)

    # inactive slots are pre-marked seen; they fill the tail after the sentinel
    tail = jnp.argsort(active.astype(jnp.int32), stable=True) + 1  # inactive first
    tour0 = jnp.zeros(v + 2, jnp.int32)
    tour, _, _ = jax.lax.fori_loop(0, v, body, (tour0, ~active, jnp.int32(0)))
    # positions count+1 = sentinel, then the inactive slots
    pos = jnp.arange(v + 2)
    inactive_list = tail  # first (v - count) entries are inactive slots
    rest_idx = jnp.clip(pos - count - 2, 0, v - 1)
    tour = jnp.where(pos == count + 1, v + 1, jnp.where(pos > count + 1, inactive_list[rest_idx], tour))
    return tour.astype(jnp.int32), count


def first_min(x: jax.Array) -> jax.Array:
    """``jnp.argmin`` of the flattened ``x`` (no NaN): the first index of the minimum, as two
    plain reductions, which XLA's CPU backend runs several times faster than its arg-reduce."""
    x = x.reshape(-1)
    return jnp.min(jnp.where(x == x.min(), jnp.arange(x.shape[0], dtype=jnp.int32), x.shape[0]))


def _apply(tour, keys):
    """``tour[argsort(keys, stable=True)]``, by ranks: one [n, n] comparison, no sort."""
    n = keys.shape[0]
    x = jnp.arange(n)
    before = (keys[None, :] < keys[:, None]) | ((keys[None, :] == keys[:, None]) & (x[None, :] < x[:, None]))
    rank = before.sum(1)
    return jnp.sum(jnp.where(rank[None, :] == x[:, None], tour[None, :], 0), 1).astype(tour.dtype)


def _shifted(p: jax.Array, k: int, axis: int) -> jax.Array:
    """``p`` read at index ``clip(x + k)`` along ``axis`` (k >= -1): static slices, no gather."""
    n = p.shape[axis]
    if k == 0:
        return p
    if k < 0:
        return jnp.concatenate([jax.lax.slice_in_dim(p, 0, 1, axis=axis),
                                jax.lax.slice_in_dim(p, 0, n - 1, axis=axis)], axis)
    last = jax.lax.slice_in_dim(p, n - 1, n, axis=axis)
    return jnp.concatenate([jax.lax.slice_in_dim(p, k, n, axis=axis)] + [last] * k, axis)


def improve(tour: jax.Array, count: jax.Array, m: jax.Array, max_iters: int = 64) -> jax.Array:
    """Best-improvement 2-opt and or-opt (segments of 1..3, either direction) until no
    move gains more than 1e-4 or ``max_iters`` moves.

    Each step reads the distances once, as the matrix in tour order ``p[x, y] = m[t[x], t[y]]``;
    every move's terms are then ``p`` shifted by fixed offsets (slices), its transpose, or
    its legs ``p[x, x + 1]``.
    """
    n = tour.shape[0]
    pos = jnp.arange(n)
    prv = jnp.clip(pos - 1, 0, n - 1)
    nxt = jnp.clip(pos + 1, 0, n - 1)
    i = pos[:, None]
    j = pos[None, :]
    ok_two = (i >= 1) & (j > i) & (j <= count)

    def best(delta, keys_of):
        k = first_min(delta)
        bi, bj = jnp.divmod(k, n)
        return delta.reshape(-1)[k], keys_of(k, bi, bj)

    def two_opt(p, p_next, leg, leg_in):
        # reverse t[i..j]: legs (t[i-1], t[i]) and (t[j], t[j+1]) become (t[i-1], t[j]) and (t[i], t[j+1])
        delta = _shifted(p, -1, 0) + p_next - leg_in[:, None] - leg[None, :]
        delta = jnp.where(ok_two, delta, jnp.inf)
        return best(delta, lambda k, bi, bj: jnp.where((pos >= bi) & (pos <= bj), bi + bj - pos, pos)
                    .astype(jnp.float32))

    def or_opt(p, p_t, p_next, leg, leg_in, seg):
        # move the segment t[i .. e] (e = i + seg - 1) between t[j] and t[j + 1]
        e = i + seg - 1
        ok = (i >= 1) & (e <= count) & ((j < i - 1) | (j > e)) & (j <= count) & (j >= 0)
        pe = jnp.clip(pos + seg - 1, 0, n - 1)
        pq = jnp.clip(pos + seg, 0, n - 1)
        # q = t[e + 1] may be the sentinel; if j == count the insertion is before the sentinel
        removed = (leg_in + p[pe, pq] - p[prv, pq])[:, None]
        fwd = p_t + _shifted(p_next, seg - 1, 0) - leg[None, :]  # m[t[j], t[i]] + m[t[e], t[j+1]] - m[t[j], t[j+1]]
        rev = _shifted(p_t, seg - 1, 0) + p_next - leg[None, :]  # m[t[j], t[e]] + m[t[i], t[j+1]] - ...
        d_f = jnp.where(ok, fwd - removed, jnp.inf)
        d_r = jnp.where(ok, rev - removed, jnp.inf)
        use_rev = d_r < d_f

        def keys_of(k, bi, bj):
            off = (pos - bi).astype(jnp.float32)
            off = jnp.where(use_rev.reshape(-1)[k], seg - 1 - off, off)
            in_seg = (pos >= bi) & (pos < bi + seg)
            return jnp.where(in_seg, bj + (off + 1) / (seg + 1), pos.astype(jnp.float32))

        return best(jnp.minimum(d_f, d_r), keys_of)

    def step(carry):
        t, it, _ = carry
        p = m[t][:, t]
        p_next = _shifted(p, 1, 1)  # p[x, y + 1]
        p_t = p.T
        leg = p[pos, nxt]  # (t[x], t[x + 1])
        leg_in = p[prv, pos]  # (t[x - 1], t[x])
        cands = [two_opt(p, p_next, leg, leg_in)] + [or_opt(p, p_t, p_next, leg, leg_in, s) for s in (1, 2, 3)]
        deltas = jnp.stack([c[0] for c in cands])
        keys = jnp.stack([c[1] for c in cands])
        b = jnp.argmin(deltas)
        better = deltas[b] < -1e-4
        t = jnp.where(better, _apply(t, keys[b]), t)
        return t, it + 1, better

    t, _, _ = jax.lax.while_loop(lambda c: c[2] & (c[1] < max_iters), step, (tour, jnp.int32(0), jnp.bool_(True)))
    return t


def random_tour(key: jax.Array, active: jax.Array) -> jax.Array:
    """A random order of the active slots, in the layout of ``nearest_neighbour``."""
    v = active.shape[0]
    count = active.sum()
    prio = jnp.where(active, jax.random.uniform(key, (v,)), 2.0 + jnp.arange(v) / v)
    slots = jnp.argsort(prio) + 1  # active (random order), then inactive
    pos = jnp.arange(v + 2)
    t = jnp.where(pos == 0, 0, jnp.where(pos <= count, slots[jnp.clip(pos - 1, 0, v - 1)],
                                         jnp.where(pos == count + 1, v + 1, slots[jnp.clip(pos - 2, 0, v - 1)])))
    return t.astype(jnp.int32)


def solve_open_tour(d_robot: jax.Array, d: jax.Array, active: jax.Array, max_iters: int = 64,
                    restarts: int = 4, key: jax.Array | None = None):
    """Open tour from the robot over the active viewpoints.

    Local search from the nearest-neighbour tour and ``restarts - 1`` random tours; the
    best is kept. Returns (order int32[V]: viewpoint slots in visiting order, -1 padded;
    cost float32).
    """
    m = augment(d_robot, d, active)
    tour, count = nearest_neighbour(m, active)
    if restarts > 1:
        key = jax.random.PRNGKey(0) if key is None else key
        rnd = jax.vmap(lambda k: random_tour(k, active))(jax.random.split(key, restarts - 1))
        starts = jnp.concatenate([tour[None], rnd])
    else:
        starts = tour[None]
    tours = jax.vmap(lambda t: improve(t, count, m, max_iters))(starts)
    costs = jax.vmap(lambda t: tour_cost(t, m, count))(tours)
    best = jnp.argmin(costs)
    tour, cost = tours[best], costs[best]
    v = active.shape[0]
    order = jnp.where(jnp.arange(v) < count, tour[1:v + 1] - 1, -1).astype(jnp.int32)
    return order, jnp.where(count > 0, cost, 0.0)


def ortools_open_tour(d_robot: np.ndarray, d: np.ndarray, time_limit_s: float = 1.0,
                      scale: float = 100.0) -> tuple[list[int], float]:
    """Reference open tour with OR-Tools (routing solver, guided local search).

    Distances are scaled to integers by ``scale`` (cm for metres); returns (order, cost).
    """
    from ortools.constraint_solver import pywrapcp, routing_enums_pb2

    v = len(d_robot)
    if v == 0:
        return [], 0.0
    size = v + 2  # 0 robot, 1..v viewpoints, v+1 free end
    full = np.zeros((size, size))
    full[0, 1:v + 1] = d_robot
    full[1:v + 1, 0] = d_robot
    full[1:v + 1, 1:v + 1] = d
    full[:, v + 1] = 0.0
    full[v + 1, :] = 0.0
    mat = np.round(full * scale).astype(np.int64)
    manager = pywrapcp.RoutingIndexManager(size, 1, [0], [v + 1])
    routing = pywrapcp.RoutingModel(manager)
    cb = routing.RegisterTransitCallback(lambda i, j: int(mat[manager.IndexToNode(i), manager.IndexToNode(j)]))
    routing.SetArcCostEvaluatorOfAllVehicles(cb)
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    params.local_search_metaheuristic = routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH
    params.time_limit.FromMilliseconds(int(time_limit_s * 1000))
    sol = routing.SolveWithParameters(params)
    if sol is None:
        raise RuntimeError("OR-Tools found no tour")
    order, idx = [], routing.Start(0)
    while not routing.IsEnd(idx):
        node = manager.IndexToNode(idx)
        if 1 <= node <= v:
            order.append(node - 1)
        idx = sol.Value(routing.NextVar(idx))
    cost = float(d_robot[order[0]] + sum(d[a, b] for a, b in zip(order[:-1], order[1:])))
    return order, cost
