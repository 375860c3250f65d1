"""``dare-jax bench rl``: environment steps per second of ARiADNE's training iteration.

One iteration = every environment takes ``collect_steps`` policy-sampled hops under vmap
(sensor, graph, reward, replay writes) and then ``updates`` SAC updates. The environments
first take ``pre_iters`` collection-only iterations (untimed), so the replay holds graphs of
mid-episode size as in training (their mean node count is reported), then the iteration is
timed after its compile; also the collection alone (``updates = 0``), so a user sees what
the learner costs, and the same iteration with ``pack_rows = 0`` (every lattice slot a row:
the layout before node packing), side by side in one run.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp

from dare_jax.rl.config import rl_preset
from dare_jax.rl.loop import init_state, make_iteration


def _time(rc, cfg, free, start, iters: int, seed: int, pre_iters: int) -> dict:
    st = init_state(rc, cfg, seed, free, start)
    pre = make_iteration(dataclasses.replace(rc, updates=0), cfg)
    for _ in range(pre_iters):
        st, _ = pre(st, free, start)
    size = int(st.replay.size)
    nodes = float(jnp.asarray(st.replay.data["obs"]["valid"][:size]).sum(-1).mean()) if size else 0.0
    it = make_iteration(rc, cfg)
    t0 = time.perf_counter()
    st, _ = it(st, free, start)
    jax.block_until_ready(st.env_steps)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(iters):
        st, _ = it(st, free, start)
    jax.block_until_ready(st.env_steps)
    dt = time.perf_counter() - t0
    steps = iters * rc.n_envs * rc.collect_steps
    return {"n_envs": rc.n_envs, "collect_steps": rc.collect_steps, "updates": rc.updates,
            "pack_rows": rc.pack_rows, "pack_levels": rc.pack_levels, "replay_nodes_per_graph": round(nodes, 1),
            "env_steps_per_s": round(steps / dt, 1), "updates_per_s": round(iters * rc.updates / dt, 2),
            "s_per_iteration": round(dt / iters, 4), "compile_s": round(compile_s, 1)}


def bench_rl(config: str = "cpu", n_envs: tuple[int, ...] = (8, 64), iters: int = 5, maps: str | None = None,
             seed: int = 0, pre_iters: int = 10) -> dict:
    from dare_jax.maps.sources import resolve_maps

    base = rl_preset(config)
    cfg = base.env_config()
    _, free, start = resolve_maps(maps or base.maps, cfg)
    free, start = jnp.asarray(free), jnp.asarray(start, jnp.int32)
    rows = []
    for n in n_envs:
        rc = dataclasses.replace(base, n_envs=int(n), warmup=0,
                                 replay_size=max(base.replay_size, int(n) * base.collect_steps))
        rows.append(_time(rc, cfg, free, start, iters, seed, pre_iters))
        if rc.pack_rows:
            rows.append(_time(dataclasses.replace(rc, pack_rows=0), cfg, free, start, iters, seed, pre_iters))
        rows.append(_time(dataclasses.replace(rc, updates=0), cfg, free, start, iters, seed, pre_iters))
    return {"bench": "rl", "config": config, "maps": maps or base.maps, "device_kind": jax.devices()[0].device_kind,
            "batch_size": base.batch_size, "results": rows,
            "authors_reference": {"workers": 32, "note": "ARiADNE collected with 32 Python worker processes"}}
