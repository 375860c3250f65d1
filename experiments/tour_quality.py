"""JAX open-tour solver vs OR-Tools on real ground-truth-planner instances.

    .venv/bin/python experiments/tour_quality.py [--maps ../shared/dare_maps/train]
        [--first 100] [--n-maps 20] [--tries 10] [--ortools-s 1.0] [--out outputs/tour_quality.json]

For maps ``first .. first + n_maps`` (string order; the default skips the 100 evaluation
maps) the ground-truth planner's set covers at its first step (its targets, candidates and
``min_gain`` exactly as ``make_expert`` builds them) give ``tries`` instances
each (robot node + chosen viewpoints, all-pairs graph distances). Each is solved by the
JAX solver with the planner's default settings and with more restarts, and by OR-Tools
(guided local search, ``--ortools-s`` seconds); prints JSON with the cost ratios.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dare_jax.core.config import EnvConfig  # noqa: E402
from dare_jax.env import env as E  # noqa: E402
from dare_jax.graph.graph import INF  # noqa: E402
from dare_jax.maps.io import list_maps, load_map  # noqa: E402
from dare_jax.planners.expert import bitset_covers, node_targets, prepare  # noqa: E402
from dare_jax.planners.tour import ortools_open_tour, solve_open_tour  # noqa: E402
from dare_jax.maps.sources import dare_maps_dir  # noqa: E402


def instances(maps_dir, first, n_maps, tries, cfg, v=48):
    files = list_maps(maps_dir)[first:first + n_maps]
    out = []

    @jax.jit
    def covers(free, start, key):
        # the planner's first step (``make_expert``'s act): its targets and candidates
        st = E.reset(key, free, start, cfg)
        prep = prepare(free, start, cfg)
        bits, _, _ = node_targets(prep, st, cfg)
        robot = st.graph.robot
        out = (jax.lax.population_count(bits).sum(-1) <= 1) | st.visited | (jnp.arange(cfg.n_nodes) == robot)
        bits = jnp.where(out[:, None], jnp.uint32(0), bits)
        cand = prep.valid & (prep.apsp[robot] < INF) & ~out
        everything = jnp.full(bits.shape[1], 0xFFFFFFFF, jnp.uint32)
        ch = bitset_covers(jax.random.split(key, tries), bits, everything, cand, v, min_gain=2)
        return ch, prep.apsp, robot

    for i, f in enumerate(files):
        free, start = load_map(f, cfg)
        ch, apsp, robot = covers(jnp.asarray(free), jnp.asarray(start), jax.random.PRNGKey(i))
        ch, apsp = np.asarray(ch), np.asarray(apsp)
        for c in ch:
            slots = np.nonzero(c)[0]
            if len(slots) >= 2:
                out.append((apsp[int(robot), slots], apsp[np.ix_(slots, slots)]))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--maps", default=str(dare_maps_dir()))
    ap.add_argument("--first", type=int, default=100)
    ap.add_argument("--n-maps", type=int, default=20)
    ap.add_argument("--tries", type=int, default=10)
    ap.add_argument("--ortools-s", type=float, default=1.0)
    ap.add_argument("--out", default="outputs/tour_quality.json")
    a = ap.parse_args()
    cfg = EnvConfig()
    inst = instances(a.maps, a.first, a.n_maps, a.tries, cfg)
    v = 48
    d0 = np.zeros((len(inst), v), np.float32)
    d = np.zeros((len(inst), v, v), np.float32)
    act = np.zeros((len(inst), v), bool)
    for i, (r, m) in enumerate(inst):
        k = len(r)
        d0[i, :k], d[i, :k, :k], act[i, :k] = r, m, True
    res = {"instances": len(inst), "viewpoints_mean": float(act.sum(1).mean()), "viewpoints_max": int(act.sum(1).max())}
    for name, restarts, iters in [("jax_default", 1, 128), ("jax_8_restarts", 8, 128)]:
        solve = jax.jit(jax.vmap(lambda x, y, z: solve_open_tour(x, y, z, iters, restarts)))
        solve(jnp.asarray(d0), jnp.asarray(d), jnp.asarray(act))[1].block_until_ready()
        t0 = time.perf_counter()
        _, cost = solve(jnp.asarray(d0), jnp.asarray(d), jnp.asarray(act))
        cost = np.asarray(cost)
        res[name] = {"ms_per_tour": round(1000 * (time.perf_counter() - t0) / len(inst), 3), "cost": cost}
    t0 = time.perf_counter()
    ort = np.array([ortools_open_tour(r, m, a.ortools_s)[1] for r, m in inst])
    res["ortools"] = {"ms_per_tour": round(1000 * (time.perf_counter() - t0) / len(inst), 1), "time_limit_s": a.ortools_s}
    for name in ("jax_default", "jax_8_restarts"):
        ratio = res[name].pop("cost") / ort
        res[name].update({"ratio_mean": float(ratio.mean()), "ratio_max": float(ratio.max()),
                          "within_1pct": float((ratio <= 1.01).mean()), "better_or_equal": float((ratio <= 1 + 1e-6).mean())})
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
