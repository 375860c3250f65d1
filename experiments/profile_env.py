"""Time each kernel of the env step under vmap, from mid-episode states.

    python experiments/profile_env.py [--batch 64] [--warmup 30] [--maps generated:512:0] [--seed 0]
    python experiments/profile_env.py --trace [--top 30]

Prints JSON: milliseconds per environment for the lidar, frontiers, graph edges, utility,
shortest paths, the whole graph build, and the whole step (Nearest hop + step). Each
kernel is jitted on its own, so the parts do not add up exactly to the step.

``--trace`` instead records 20 scanned steps (as ``dare-jax bench env`` runs them) with the
JAX profiler and lists XLA's operations by their summed time: name, calls, output shape and
the JAX operation they came from. Times are per thread (two threads overlap), so they add
up to more than the wall time.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.core.config import EnvConfig
from dare_jax.env import env as E
from dare_jax.belief.frontiers import frontiers
from dare_jax.planners.rollout import reset_batch
from dare_jax.belief.sensor import sense
from dare_jax.graph import graph as G
from dare_jax.graph.utility import observed_counts
from dare_jax.maps.sources import resolve_maps
from dare_jax.planners.classic import NEAREST
from dare_jax.runs.runtime import enable_compilation_cache


def _total(tree):
    return sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree_util.tree_leaves(tree))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--warmup", type=int, default=30, help="Nearest steps before timing")
    ap.add_argument("--maps", default="generated:512:0")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--trace", action="store_true", help="profile the scanned step, operation by operation")
    ap.add_argument("--top", type=int, default=30, help="operations listed with --trace")
    a = ap.parse_args()
    enable_compilation_cache()
    cfg, b = EnvConfig(), a.batch
    _, free, start = resolve_maps(a.maps, cfg, limit=b)
    keys = jax.random.split(jax.random.PRNGKey(a.seed), b)
    free, start = (np.concatenate([x] * -(-b // x.shape[0]))[:b] for x in (free, start))  # fewer maps than b: repeat them
    st = jax.jit(reset_batch, static_argnums=3)(keys, jnp.asarray(free), jnp.asarray(start), cfg)

    def one(s):
        target, _, _ = NEAREST.act((), s)
        return E.step(s, target, cfg)[0]

    st = jax.jit(lambda s: jax.lax.scan(lambda s, _: (jax.vmap(one)(s), None), s, None, length=a.warmup)[0])(st)
    if a.trace:
        return trace(one, st, a.top)
    robot = jax.vmap(lambda g, n: g.cells[n])(st.graph, st.node)
    fr = jax.vmap(lambda bel, s: frontiers(bel, s, cfg))(st.belief, st.start)

    def timed(f, *args):
        g = jax.jit(jax.vmap(lambda *x: _total(f(*x))))
        jax.block_until_ready(g(*args))
        best = float("inf")
        for _ in range(a.reps):
            t0 = time.perf_counter()
            jax.block_until_ready(g(*args))
            best = min(best, time.perf_counter() - t0)
        return round(1e3 * best / b, 4)

    g = st.graph
    out = {
        "lidar (sense)": timed(lambda bel, f, c: sense(bel, f, c, cfg), st.belief, st.free_gt, robot),
        "frontiers": timed(lambda bel, s: frontiers(bel, s, cfg), st.belief, st.start),
        "graph edges": timed(lambda bel, c, v: G.edge_table(bel, c, v, cfg), st.belief, g.cells, g.valid),
        "utility (observed counts)": timed(lambda bel, f, s, v: observed_counts(bel, f, s, v, cfg),
                                           st.belief, fr, st.start, g.valid),
        "shortest paths": timed(lambda e, r: G.shortest_paths(e, r, cfg), g.edges, st.node),
        "graph build (all of it)": timed(lambda bel, s, r, v: G.build_graph(bel, s, r, v, cfg),
                                         st.belief, st.start, st.node, st.visited),
        "whole step (Nearest hop + step)": timed(one, st),
    }
    print(json.dumps({"batch": b, "warmup_steps": a.warmup, "maps": a.maps, "ms_per_env": out,
                      "mean_frontier_points": float(fr.count.mean()), "mean_nodes": float(g.valid.sum(1).mean()),
                      "device": jax.devices()[0].device_kind}, indent=2))


def trace(one, st, top: int) -> None:
    """Profile 20 scanned steps; print XLA's operations by summed time (JSON)."""
    import collections
    import glob
    import gzip
    import re
    import tempfile

    run = jax.jit(lambda s: jax.lax.scan(lambda s, _: (jax.vmap(one)(s), None), s, None, length=20)[0])
    jax.block_until_ready(run(st))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            jax.block_until_ready(run(st))
        (path,) = glob.glob(f"{d}/**/perfetto_trace.json.gz", recursive=True)
        events = json.load(gzip.open(path))
    events = events["traceEvents"] if isinstance(events, dict) else events
    total, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(("$", "ThunkExecutor")):
            total[e["name"]] += e.get("dur", 0)
            calls[e["name"]] += 1
    hlo = run.lower(st).compile().as_text()
    rows = []
    for name, us in total.most_common(top):
        m = re.search(r"\n\s*%?" + re.escape(name) + r" = (\S+)[^\n]*", hlo)
        op = re.search(r'op_name="([^"]*)"', m.group(0)) if m else None
        rows.append({"op": name, "ms": round(us / 1e3, 2), "calls": calls[name],
                     "shape": m.group(1) if m else None, "from": op.group(1).split("/")[-1] if op else None})
    print(json.dumps({"batch": st.node.shape[0], "steps": 20, "ops": rows}, indent=1))


if __name__ == "__main__":
    main()
