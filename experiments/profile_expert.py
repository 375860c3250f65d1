"""Where a step of the ground-truth planner goes: each part timed alone, one episode
(unbatched), from a mid-episode state.

    python experiments/profile_expert.py [--maps DIR|generated:N:SEED] [--map-index 0] [--warmup 24]
        [--calls 20] [--seed 0]

Prints JSON: milliseconds per call of the whole ``act``, the env step, the node targets,
the ``tries`` set covers (vmapped, as ``act`` runs them, and one after another), the
``tries`` open tours (vmapped, and one after another), and the viewpoints each cover chose.
Each part is jitted on its own, so the parts do not add up exactly to ``act``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.core.config import STEP_CAP, EnvConfig
from dare_jax.env import env as E
from dare_jax.evaluation.harness import episode_keys
from dare_jax.graph.graph import INF
from dare_jax.maps.sources import dare_maps_dir, resolve_maps
from dare_jax.planners import expert as X
from dare_jax.planners import rollout as R


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=None, help="default: the authors' maps ($DARE_MAPS_DIR)")
    ap.add_argument("--map-index", type=int, default=0)
    ap.add_argument("--warmup", type=int, default=24, help="expert steps before the timed state")
    ap.add_argument("--calls", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    cfg = dataclasses.replace(EnvConfig(), max_steps=STEP_CAP)
    maps = a.maps or str(dare_maps_dir())
    _, free, start = resolve_maps(maps, cfg, limit=a.map_index + 1)
    planner = X.make_expert(cfg)
    tries, v, iters = 10, 48, 128  # make_expert's defaults
    keys = episode_keys(a.seed, 1)
    st, ps = R._start_jit(planner, (), keys, jnp.asarray(free[a.map_index:][:1]),
                          jnp.asarray(start[a.map_index:][:1]), cfg)
    left = a.warmup
    while left > 0:
        n = min(16, left)
        _, st, ps, _ = R._advance(planner, (), st, ps, jnp.ones(1, bool), jnp.int32(n), cfg, 16, False)
        left -= n
    s, p = jax.tree_util.tree_map(lambda x: x[0], (st, ps))
    prep = p.prep
    rows = {}

    def timed(name, fn, *args):
        f = jax.jit(fn)
        out = jax.block_until_ready(f(*args))
        t0 = time.perf_counter()
        for _ in range(a.calls):
            out = f(*args)
        jax.block_until_ready(out)
        rows[name] = round(1000 * (time.perf_counter() - t0) / a.calls, 2)
        return out

    timed("act", planner.act, p, s)
    timed("env_step", lambda s: E.step(s, s.graph.robot, cfg), s)
    bits, _, _ = timed("node_targets", lambda s: X.node_targets(prep, s, cfg), s)
    out = p.out | (jax.lax.population_count(bits).sum(-1) <= 1) | s.visited
    bits = jnp.where(out[:, None], jnp.uint32(0), bits)
    cand = prep.valid & (prep.apsp[s.graph.robot] < INF) & ~out
    unc = jnp.full(bits.shape[1], 0xFFFFFFFF, jnp.uint32)

    def covers_of(k):
        return X.bitset_covers(k, bits, unc, cand, v, min_gain=2)

    k_try = jax.random.split(jax.random.PRNGKey(a.seed), tries)
    covers = timed("set_covers_vmapped", covers_of, k_try)
    timed("set_covers_one_by_one", lambda k: jax.lax.map(lambda k1: covers_of(k1[None])[0], k), k_try)
    robot = s.graph.robot

    def tour(chosen, k):
        return X.viewpoint_tour(prep.apsp, robot, chosen, v, iters, 1, k)[1]

    k_tour = jax.random.split(jax.random.PRNGKey(a.seed + 1), tries)
    timed("tours_vmapped", lambda c, k: jax.vmap(tour)(c, k), covers, k_tour)
    timed("tours_one_by_one", lambda c, k: jax.lax.map(lambda x: tour(*x), (c, k)), covers, k_tour)
    print(json.dumps({"maps": maps, "map_index": a.map_index, "warmup_steps": a.warmup, "seed": a.seed,
                      "device": jax.devices()[0].device_kind, "ms_per_call": rows,
                      "viewpoints_per_cover": np.asarray(covers.sum(-1)).tolist(),
                      "words_per_node": int(bits.shape[1]), "candidate_nodes": int(cand.sum())}))


if __name__ == "__main__":
    main()
