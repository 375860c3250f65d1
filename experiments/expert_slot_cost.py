"""What a batch slot of the ground-truth planner costs when its episode is running, and when
it has ended, against the same episodes in a smaller batch.

    python experiments/expert_slot_cost.py [--batch 16] [--steps 12] [--maps generated:16:0] [--seed 0]

Every episode of a batch is first run to its end; then K slots get a fresh episode (K = B,
B/2, B/4, 1) and ``--steps`` batch steps are timed with the other slots ended. Beside that,
batches of 1 and B/4 fresh episodes alone. Prints JSON: milliseconds a batch step.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp

from dare_jax.core.config import STEP_CAP, EnvConfig
from dare_jax.evaluation.harness import episode_keys
from dare_jax.maps.sources import resolve_maps
from dare_jax.planners import get_planner
from dare_jax.planners import rollout as R


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--maps", default="generated:16:0")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    b, n = a.batch, a.steps
    cfg = dataclasses.replace(EnvConfig(), max_steps=STEP_CAP)
    _, free, start = resolve_maps(a.maps, cfg)
    free = jnp.asarray([free[i % len(free)] for i in range(b)])
    start = jnp.asarray([start[i % len(start)] for i in range(b)])
    planner = get_planner("optimal", cfg)
    params = R._params(planner)
    keys = episode_keys(a.seed, b)

    @jax.jit
    def finish(st, ps):
        _, st, ps, _ = R._steps(planner, cfg, False, params, st, ps, None, STEP_CAP, lambda s: ~jnp.all(s.done))
        return st, ps

    def timed(st, ps, active) -> float:
        args = (planner, params, st, ps, active, jnp.int32(n), cfg, n, False)
        jax.block_until_ready(R._advance(*args))  # compile and warm
        t0 = time.perf_counter()
        t, *_ = jax.block_until_ready(R._advance(*args))
        return round(1000 * (time.perf_counter() - t0) / int(t), 1)

    ended = finish(*R._start_jit(planner, params, keys, free, start, cfg))
    rows = []
    for k in sorted({b, max(1, b // 2), max(1, b // 4), 1}, reverse=True):
        st, ps = ended
        for j in range(k):
            new = R._start_jit(planner, params, keys[j:j + 1], free[j:j + 1], start[j:j + 1], cfg)
            st, ps = R._put(jnp.int32(j), new, (st, ps))
        rows.append({"batch": b, "running": k, "ms_per_batch_step": timed(st, ps, jnp.arange(b) < k)})
    for k in sorted({1, max(1, b // 4)}):
        st, ps = R._start_jit(planner, params, keys[:k], free[:k], start[:k], cfg)
        rows.append({"batch": k, "running": k, "ms_per_batch_step": timed(st, ps, jnp.ones(k, bool))})
    print(json.dumps({"maps": a.maps, "seed": a.seed, "steps": n, "device": jax.devices()[0].device_kind,
                      "results": rows}))


if __name__ == "__main__":
    main()
