"""``make demo``: the main job on an embedded default (generated maps, no files needed)."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.core.cells import UNKNOWN
from dare_jax.core.config import STEP_CAP, EnvConfig
from dare_jax.evaluation.harness import episode_keys, evaluate
from dare_jax.evaluation.registry import get_planner
from dare_jax.evaluation.viz import grid, render_belief, write_png
from dare_jax.maps.sources import resolve_maps
from dare_jax.planners.rollout import reset_batch, rollout


def run_demo(out: Path, n_maps: int = 8, seed: int = 0, planners=("nearest", "utility"),
             max_steps: int = STEP_CAP, weights: str | Path | None = None) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = EnvConfig(max_steps=max_steps)
    spec = f"generated:{n_maps}:{seed}"
    t0 = time.perf_counter()
    names, free, start = resolve_maps(spec, cfg)
    t_gen = time.perf_counter() - t0

    # 1. one batched sensor sweep from every start
    t0 = time.perf_counter()
    states = jax.jit(reset_batch, static_argnums=3)(episode_keys(seed, n_maps), jnp.asarray(free),
                                                     jnp.asarray(start), cfg)
    jax.block_until_ready(states)
    t_reset = time.perf_counter() - t0
    seen = np.asarray((states.belief != UNKNOWN).sum((1, 2)))
    nfront = np.asarray(states.graph.frontiers.count)
    nodes = np.asarray(states.graph.valid.sum(1))
    print(f"{n_maps} maps generated in {t_gen:.2f} s, sensed + graphs built in {t_reset:.2f} s (incl. compile)\n")
    print("| map | free fraction | cells seen | frontier points | nodes |")
    print("|---|---|---|---|---|")
    for i, n in enumerate(names):
        print(f"| {n} | {free[i].mean():.3f} | {seen[i]} | {nfront[i]} | {nodes[i]} |")
    print()

    # 2. batched exploration with each planner
    opts = {"dare": {"weights": str(weights)}} if weights else {}
    results = evaluate(list(planners), spec, out, cfg, seed=seed, gif=True, gif_limit=1, planner_options=opts)
    print((out / "table.md").read_text())

    # 3. ground truth vs belief, at the start and at the end (first planner)
    final, _ = rollout(get_planner(planners[0], cfg, **opts.get(planners[0], {})), episode_keys(seed, n_maps), jnp.asarray(free),
                       jnp.asarray(start), cfg, cfg.max_steps)
    k = min(4, n_maps)
    rows = [[render_belief(np.where(free[i], 0, 1).astype(np.int8), scale=1) for i in range(k)],
            [render_belief(np.asarray(states.belief[i]), free[i], scale=1) for i in range(k)],
            [render_belief(np.asarray(final.belief[i]), free[i], scale=1) for i in range(k)]]
    write_png(out / "belief.png", grid(rows))
    print(f"wrote {out}/belief.png (rows: ground truth, belief after the first sweep, belief after "
          f"{planners[0]} explored), {out}/table.md, {out}/results.json, {out}/distances.png, {out}/gifs/")
    return results
