"""TARE Local (Cao et al. 2021), on the robot's current belief graph.

Each step: the candidate viewpoints are the nodes with utility (the ``n_candidates``
highest when there are more); ``tries`` probabilistic greedy set covers pick viewpoint
sets that cover every frontier point the candidates observe; for each, the shortest open
tour from the robot through them over graph distances (JAX nearest neighbour + 2-opt +
or-opt, ``dare_jax.planners.tour``; the authors' OR-Tools gives tours within 1% on
such instances but needs a host round trip per tour, the JAX solver runs inside the
batched rollout); the shortest tour of the tries is kept and the robot takes one hop
along the graph path to its first viewpoint, then replans.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from dare_jax.core.config import EnvConfig
from dare_jax.graph.graph import INF, distances_from
from dare_jax.graph.utility import observations
from dare_jax.planners import register
from dare_jax.planners.base import PLAN_LEN, Planner, path_to
from dare_jax.planners.classic import nearest_act
from dare_jax.planners.setcover import greedy_cover
from dare_jax.planners.tour import solve_open_tour


# cached: an equal call returns the same Planner, so jit reuses its compiled rollout
@functools.lru_cache(maxsize=None)
def make_tare(cfg: EnvConfig, tries: int = 10, n_candidates: int = 32, max_viewpoints: int = 24,
              tour_iters: int = 64) -> Planner:
    u = n_candidates

    def init(key, state):
        return key

    def act(key, state):
        g = state.graph
        key, k_try = jax.random.split(key)
        # candidates: highest-utility nodes
        score = jnp.where((g.utility > 0) & (g.dist < INF), g.utility, 0)
        top, cand = jax.lax.top_k(score, u)
        candidate = top > 0
        node, sees = observations(state.belief, g.frontiers, state.start, g.valid, cfg)
        # cover[u, f]: candidate u sees point f
        match = node[None, :, :] == cand[:, None, None]  # [U, F, P]
        cover = jnp.any(match & sees[None], axis=-1) & candidate[:, None]
        chosen, _ = jax.vmap(lambda k: greedy_cover(k, cover, candidate, max_viewpoints))(
            jax.random.split(k_try, tries))
        # graph distances between candidates
        dist_c = distances_from(g.edges, cand, cfg)
        d_uu = dist_c[:, cand]
        d_uu = jnp.minimum(d_uu, d_uu.T)
        d_r = g.dist[cand]
        orders, costs = jax.vmap(lambda a: solve_open_tour(d_r, d_uu, a, tour_iters, restarts=1))(chosen)
        costs = jnp.where(chosen.any(1), costs, jnp.inf)
        best = jnp.argmin(costs)
        first = orders[best, 0]
        target = jnp.where(first >= 0, cand[jnp.maximum(first, 0)], -1)
        plan = path_to(g.pred, target, g.robot, PLAN_LEN)
        has = (target >= 0) & (plan[0] >= 0)
        fb_hop, _, fb_plan = nearest_act((), state)
        hop = jnp.where(has, plan[0], fb_hop)
        return hop.astype(jnp.int32), key, jnp.where(has, plan, fb_plan)

    return Planner("tare", init, act,
                   description=f"TARE Local: {tries} set-cover tries over {u} candidates, JAX open-tour solver")


register("tare")(lambda cfg, **kw: make_tare(cfg, **kw))
