"""NBVP (Bircher et al. 2016), 2-D graph version.

Each step grows a random tree over graph edges from the robot's node, RRT-style: sample a
known node, extend the tree node nearest to it (Euclidean) by the edge that gets closest
to the sample, to a node not yet in the tree; ``tree_size`` nodes at most, ``2 *
tree_size`` tries (the iteration cap). The gain of a branch (the path from the root to a
tree node) is the sum of its nodes' utilities, each discounted by ``exp(-lambda * cost to
reach it)``, lambda = 0.25 per metre (the reference implementation's value in its code;
chosen on the tuning maps, docs/experiments/nbvp-settings.md). The
first edge of the best branch is executed and the rest of the branch seeds the next
tree (inserted first, as far as its edges still exist). When no branch has gain the
robot falls back to the shortest path to the nearest node with utility (the tree is
local; without the fallback it would wander once all gain is out of its reach).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from dare_jax.core.config import EnvConfig
from dare_jax.graph import lattice
from dare_jax.planners import register
from dare_jax.planners.base import PLAN_LEN, Planner
from dare_jax.planners.classic import nearest_act


@struct.dataclass
class NBVPState:
    key: jax.Array
    branch: jax.Array  # int32[M] rest of the last best branch (after the executed hop), -1 pad


# cached: an equal call returns the same Planner, so jit reuses its compiled rollout
@functools.lru_cache(maxsize=None)
def make_nbvp(cfg: EnvConfig, lam: float = 0.25, tree_size: int = 48, tries: int | None = None,
              per_edge: bool = False) -> Planner:
    nbr_t = jnp.asarray(lattice.neighbour_table(cfg)[0])
    length_t = jnp.asarray(lattice.edge_lengths(cfg))
    m = tree_size
    tries = tries or 2 * tree_size

    def init(key, state):
        return NBVPState(key=key, branch=jnp.full(m, -1, jnp.int32))

    def act(ps: NBVPState, state):
        g = state.graph
        key, k_grow = jax.random.split(ps.key)
        n_nodes = g.valid.shape[0]
        tree = jnp.full(m, -1, jnp.int32).at[0].set(g.robot)
        parent = jnp.full(m, -1, jnp.int32)
        cost = jnp.zeros(m, jnp.float32)
        gain = jnp.zeros(m, jnp.float32)
        in_tree = jnp.zeros(n_nodes, jnp.bool_).at[g.robot].set(True)

        def add(carry, node, j, k):
            tree, parent, cost, gain, in_tree, size = carry
            c = cost[j] + length_t[k]
            gn = gain[j] + g.utility[node] * jnp.exp(-lam * (length_t[k] if per_edge else c))
            return (tree.at[size].set(node), parent.at[size].set(j), cost.at[size].set(c),
                    gain.at[size].set(gn), in_tree.at[node].set(True), size + 1)

        def seed(i, carry):
            size = carry[5]
            node = ps.branch[i]
            j = size - 1  # the previous seeded node (the root for i = 0)
            prev = carry[0][j]
            hit = (nbr_t[prev] == node) & g.edges[prev]
            k = jnp.argmax(hit)
            ok = (node >= 0) & hit.any() & ~carry[4][jnp.maximum(node, 0)] & (size < m) & (j == i)
            return jax.lax.cond(ok, lambda c: add(c, node, j, k), lambda c: c, carry)

        carry = (tree, parent, cost, gain, in_tree, jnp.int32(1))
        carry = jax.lax.fori_loop(0, m, seed, carry)

        pos = g.cells.astype(jnp.float32)

        def grow(i, carry):
            # RRT on the graph: sample a known node, extend the Euclidean-nearest tree node
            # by the edge that gets closest to the sample
            tree_, size = carry[0], carry[5]
            ks, _ = jax.random.split(jax.random.fold_in(k_grow, i))
            goal = jax.random.categorical(ks, jnp.where(g.valid, 0.0, -jnp.inf))
            d_tree = jnp.where(jnp.arange(m) < size,
                               jnp.sum((pos[jnp.maximum(tree_, 0)] - pos[goal]) ** 2, -1), jnp.inf)
            j = jnp.argmin(d_tree)
            node = tree_[j]
            cand = g.edges[node] & ~carry[4][nbr_t[node]]
            d_nb = jnp.where(cand, jnp.sum((pos[nbr_t[node]] - pos[goal]) ** 2, -1), jnp.inf)
            k = jnp.argmin(d_nb)
            ok = cand.any() & (size < m)
            return jax.lax.cond(ok, lambda c: add(c, nbr_t[node, k], j, k), lambda c: c, carry)

        tree, parent, cost, gain, in_tree, size = jax.lax.fori_loop(0, tries, grow, carry)
        gain = jnp.where(jnp.arange(m) < size, gain, -1.0)
        best = jnp.argmax(gain)

        # branch root -> best as node slots (walk parents back, then reverse)
        def back(carry, _):
            j = carry
            return jnp.where(j > 0, parent[j], 0), jnp.where(j > 0, tree[j], -1)

        _, chain = jax.lax.scan(back, best, None, length=m)
        count = (chain >= 0).sum()
        idx = count - 1 - jnp.arange(m)
        branch = jnp.where(idx >= 0, chain[jnp.clip(idx, 0, m - 1)], -1)
        use_tree = gain[best] > 0
        fb_hop, _, fb_plan = nearest_act((), state)
        hop = jnp.where(use_tree, branch[0], fb_hop)
        plan_tree = jnp.full(PLAN_LEN, -1, jnp.int32).at[: min(PLAN_LEN, m)].set(branch[:PLAN_LEN])
        plan = jnp.where(use_tree, plan_tree, fb_plan)
        rest = jnp.where(use_tree, jnp.concatenate([branch[1:], jnp.full(1, -1, jnp.int32)]), -1)
        return hop.astype(jnp.int32), NBVPState(key=key, branch=rest), plan

    return Planner("nbvp", init, act, description=f"NBVP random tree, lambda={lam}/m, {m} nodes, {tries} tries")


register("nbvp")(lambda cfg, **kw: make_nbvp(cfg, **kw))
