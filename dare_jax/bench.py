"""Benchmarks: plain functions returning JSON-able dicts (the CLI prints them)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.config import EnvConfig
from dare_jax.env import env as E
from dare_jax.env.rollout import reset_batch
from dare_jax.graph.observation import observe
from dare_jax.maps.sources import resolve_maps
from dare_jax.planners.classic import NEAREST


def _tile(a: np.ndarray, b: int) -> np.ndarray:
    reps = -(-b // a.shape[0])
    return np.concatenate([a] * reps)[:b]


def state_bytes(state) -> int:
    return int(sum(x.nbytes for x in jax.tree_util.tree_leaves(state)))


def bench_env(batch_sizes=(1, 64, 512), steps: int = 20, maps: str = "generated:512:0",
              seed: int = 0, cfg: EnvConfig | None = None) -> dict:
    """Throughput of the full env step: Nearest action, hop, lidar, frontiers, graph
    (edges, utility, shortest paths, guidepost) and the DARE observation."""
    cfg = cfg or EnvConfig()
    _, free, start = resolve_maps(maps, cfg, limit=max(batch_sizes))

    def one(state):
        target, _, _ = NEAREST.act((), state)
        new, _ = E.step(state, target, cfg)
        return new, observe(new.graph, cfg).node_features.sum()

    @jax.jit
    def run(states):
        def body(s, _):
            s, x = jax.vmap(one)(s)
            return s, x.sum()

        return jax.lax.scan(body, states, None, length=steps)

    rows = []
    for b in batch_sizes:
        keys = jax.random.split(jax.random.PRNGKey(seed), b)
        states = jax.jit(reset_batch, static_argnums=3)(keys, jnp.asarray(_tile(free, b)),
                                                         jnp.asarray(_tile(start, b)), cfg)
        jax.block_until_ready(states)
        t0 = time.perf_counter()
        compiled = run.lower(states).compile()
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(states))  # warm
        t0 = time.perf_counter()
        out = compiled(states)
        jax.block_until_ready(out)
        dt = time.perf_counter() - t0
        rows.append({
            "batch": b,
            "env_steps_per_s": round(b * steps / dt, 1),
            "ms_per_batch_step": round(1000 * dt / steps, 3),
            "compile_s": round(compile_s, 2),
            "state_bytes_per_env": state_bytes(states) // b,
            "device": jax.devices()[0].device_kind,
        })
    return {"benchmark": "env", "device": str(jax.devices()[0].device_kind), "platform": jax.default_backend(),
            "steps": steps, "maps": maps, "results": rows,
            "authors_reference": {"ms_per_step_one_core": 55.0, "steps_per_s_two_processes": 36.0}}
