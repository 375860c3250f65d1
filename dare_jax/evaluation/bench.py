"""Benchmarks: plain functions returning JSON-able dicts (the CLI prints them)."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.core.config import STEP_CAP, EnvConfig
from dare_jax.env import env as E
from dare_jax.graph.observation import observe
from dare_jax.maps.sources import resolve_maps
from dare_jax.planners.classic import NEAREST
from dare_jax.planners.rollout import reset_batch
from dare_jax.runs.runtime import batch_sharding


def _tile(a: np.ndarray, b: int) -> np.ndarray:
    reps = -(-b // a.shape[0])
    return np.concatenate([a] * reps)[:b]


def state_bytes(state) -> int:
    return int(sum(x.nbytes for x in jax.tree_util.tree_leaves(state)))


def _memory(compiled) -> dict:
    """What XLA reports of a compiled program's memory (empty where the backend reports nothing)."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return {}
    if m is None or getattr(m, "temp_size_in_bytes", None) is None:
        return {}
    return {"temp_bytes": int(m.temp_size_in_bytes)}


def bench_env(batch_sizes=(1, 64, 512), steps: int = 20, maps: str = "generated:512:0",
              seed: int = 0, cfg: EnvConfig | None = None, warmup: int = 30, repeats: int = 3) -> dict:
    """Throughput of the full env step: Nearest action, hop, lidar, frontiers, graph
    (edges, utility, shortest paths, guidepost) and the DARE observation.

    Timed from mid-episode states (``warmup`` Nearest steps first): early steps have
    few nodes and frontier points and would flatter the figure."""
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
        f_b, s_b = jnp.asarray(_tile(free, b)), jnp.asarray(_tile(start, b))
        sh = batch_sharding()
        if sh is not None and b % len(jax.devices()) == 0:
            keys, f_b, s_b = jax.device_put((keys, f_b, s_b), sh)
        states = jax.jit(reset_batch, static_argnums=3)(keys, f_b, s_b, cfg)
        jax.block_until_ready(states)
        t0 = time.perf_counter()
        compiled = run.lower(states).compile()
        compile_s = time.perf_counter() - t0
        for _ in range(max(0, warmup) // steps):  # advance to mid-episode states
            states, _ = compiled(states)
        jax.block_until_ready(compiled(states))  # warm
        runs = []
        for _ in range(max(1, repeats)):  # the same steps from the same states each time
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(states))
            runs.append(time.perf_counter() - t0)
        dt = min(runs)
        mem = _memory(compiled)
        rows.append({
            "batch": b,
            "env_steps_per_s": round(b * steps / dt, 1),
            "runs_env_steps_per_s": [round(b * steps / r, 1) for r in runs],
            "ms_per_batch_step": round(1000 * dt / steps, 3),
            "compile_s": round(compile_s, 2),
            "run_s": round(dt, 3),
            "state_bytes_per_env": state_bytes(states) // b,
            "state_bytes_total": state_bytes(states),
            "step_temp_bytes": mem.get("temp_bytes"),  # XLA's scratch for the scanned steps (None where unknown)
            "device": jax.devices()[0].device_kind, "devices": len(jax.devices()),
        })
    return {"benchmark": "env", "device": str(jax.devices()[0].device_kind), "platform": jax.default_backend(),
            "steps": steps, "warmup_steps": (max(0, warmup) // steps) * steps, "maps": maps, "results": rows,
            "authors_reference": {"ms_per_step_one_core": 55.0, "steps_per_s_two_processes": 36.0}}


def bench_planners(planners=("nearest", "utility", "nbvp", "tare"), batch: int = 64,
                   maps: str = "generated:64:0", max_steps: int = STEP_CAP, seed: int = 0,
                   cfg: EnvConfig | None = None) -> dict:
    """Episodes per second per planner at one batch (full episodes, compile excluded),
    beside the cost of the env step alone (Nearest action, graph included)."""
    from dare_jax.evaluation.harness import episode_keys
    from dare_jax.planners import get_planner
    from dare_jax.planners.rollout import compile_rollout

    cfg = dataclasses.replace(cfg or EnvConfig(), max_steps=max_steps)
    _, free, start = resolve_maps(maps, cfg, limit=batch)
    free, start = jnp.asarray(_tile(free, batch)), jnp.asarray(_tile(start, batch))
    keys = episode_keys(seed, batch)
    rows = []
    for name in planners:
        planner = get_planner(name, cfg)
        t0 = time.perf_counter()
        compiled = compile_rollout(planner, keys, free, start, cfg, max_steps)
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        st, _ = compiled(keys, free, start)
        jax.block_until_ready(st)
        dt = time.perf_counter() - t0
        steps = int(np.asarray(st.steps).sum())
        rows.append({"planner": name, "episodes_per_s": round(batch / dt, 3), "wall_s": round(dt, 2),
                     "env_steps_per_s": round(steps / dt, 1), "mean_steps": round(steps / batch, 1),
                     "success_rate": float(np.asarray(st.done).mean()), "compile_s": round(compile_s, 2)})
    graph = bench_env(batch_sizes=(batch,), steps=10, maps=maps, seed=seed, cfg=cfg)["results"][0]
    return {"benchmark": "planners", "device": jax.devices()[0].device_kind, "batch": batch, "maps": maps,
            "max_steps": max_steps, "results": rows,
            "graph_step_only": {"env_steps_per_s": graph["env_steps_per_s"],
                                "ms_per_batch_step": graph["ms_per_batch_step"]}}


def bench_stream(planner_name: str = "optimal", batch: int = 16, episodes: int = 64,
                 maps: str = "generated:16:0", max_steps: int = STEP_CAP, seed: int = 0,
                 cfg: EnvConfig | None = None) -> dict:
    """Episodes per hour of ``episodes`` episodes in batches of ``batch``, each run until
    its longest episode ends (what ``demos`` does), beside the same episodes streamed
    through ``batch`` slots (``planners.rollout.stream``: a slot takes the next episode as
    its own ends). Both run the same episodes (keys, maps, starts; no graph records) after
    an untimed compile; ``speedup`` is batched time over streamed time."""
    from dare_jax.planners import get_planner
    from dare_jax.planners.rollout import compile_rollout, stream

    cfg, setup = _episodes(maps, episodes, max_steps, seed, cfg or EnvConfig())
    planner = get_planner(planner_name, cfg)

    t0 = time.perf_counter()  # compile: every program the stream calls (a start, the steps, a refill),
    # on batch + 1 episodes taken in turn from the timed ones (there may be fewer of those)
    for _ in stream(planner, lambda pos: setup(np.asarray(pos) % episodes), batch + 1, cfg, 1, batch,
                    record_graph=False):
        pass
    pad = -(-episodes // batch) * batch
    idx = np.arange(pad) % episodes
    compiled = compile_rollout(planner, *setup(idx[:batch]), cfg, max_steps)
    compile_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    done = steps = 0
    for _, final, _ in stream(planner, setup, episodes, cfg, max_steps, batch, record_graph=False):
        done += int(final["done"])
        steps += int(final["steps"])
    stream_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    b_steps = _batched_steps(compiled, setup, idx, episodes, batch)
    batched_s = time.perf_counter() - t0
    if b_steps != steps:
        raise RuntimeError(f"the streamed episodes took {steps} steps, the batched ones {b_steps}")
    return {"planner": planner_name, "device": jax.devices()[0].device_kind, "batch": batch, "episodes": episodes,
            "mean_steps": round(steps / episodes, 1), "success_rate": round(done / episodes, 4),
            "compile_s": round(compile_s, 2),
            "streamed": _timing(stream_s, episodes, steps), "batched": _timing(batched_s, episodes, steps),
            "speedup": round(batched_s / stream_s, 3)}


def _timing(wall_s: float, episodes: int, steps: int) -> dict:
    return {"wall_s": round(wall_s, 2), "episodes_per_hour": round(3600 * episodes / wall_s, 1),
            "s_per_planning_step": round(wall_s / steps, 5)}


def _episodes(maps: str, episodes: int, max_steps: int, seed: int, cfg: EnvConfig):
    """(cfg at the step cap, ``setup(positions) -> (keys, free, start)``) for ``episodes``
    episodes keyed by ``seed``, taking the maps in turn."""
    from dare_jax.evaluation.harness import episode_keys

    cfg = dataclasses.replace(cfg, max_steps=max_steps)
    _, free, start = resolve_maps(maps, cfg)
    free, start = _tile(free, episodes), _tile(start, episodes)
    keys = episode_keys(seed, episodes)

    def setup(pos):
        return keys[pos], jnp.asarray(free[pos]), jnp.asarray(start[pos])

    return cfg, setup


def _batched_steps(run, setup, order: np.ndarray, n: int, batch: int) -> int:
    """Run the episodes ``order`` (padded to a multiple of ``batch``) in batches; the steps
    of its first ``n`` (the padding's copies not counted)."""
    steps = 0
    for a in range(0, len(order), batch):
        st, _ = run(*setup(order[a:a + batch]))
        steps += int(np.asarray(st.steps)[:n - a].sum())
    return steps


def expert_worker() -> None:
    """One process of ``bench_expert_workers`` (argument: its JSON settings): compiles the
    ground-truth rollout for its share of the episodes, says ``ready``, waits for a line on
    stdin, runs the share in batches and prints its timing as JSON."""
    import json
    import sys

    from dare_jax.planners import get_planner
    from dare_jax.planners.rollout import compile_rollout

    a = json.loads(sys.argv[1])
    cfg, setup = _episodes(a["maps"], a["episodes"], a["max_steps"], a["seed"], EnvConfig(**a["cfg"]))
    mine = np.arange(a["first"], a["stop"])
    batch = a["batch"]
    pad = np.concatenate([mine, np.full(-len(mine) % batch, mine[-1])])

    t0 = time.perf_counter()
    run = compile_rollout(get_planner("optimal", cfg), *setup(pad[:batch]), cfg, cfg.max_steps)
    jax.block_until_ready(run(*setup(pad[:batch])))  # the first call, untimed
    compile_s = time.perf_counter() - t0
    print("ready", flush=True)
    sys.stdin.readline()
    t0 = time.perf_counter()
    steps = _batched_steps(run, setup, pad, len(mine), batch)
    print(json.dumps({"episodes": len(mine), "steps": steps, "wall_s": time.perf_counter() - t0,
                      "compile_s": compile_s}), flush=True)


def bench_expert_workers(workers: int, batch: int = 1, episodes: int = 32, maps: str = "generated:16:0",
                         max_steps: int = STEP_CAP, seed: int = 0, cfg: EnvConfig | None = None) -> dict:
    """Episodes per hour of ``workers`` single-threaded processes side by side (as ``demos
    --workers``), each running its contiguous share of the same episodes in batches: every
    worker compiles first, then all start together; the rate is all episodes over the
    slowest worker's time."""
    import json
    import subprocess
    import sys
    import tempfile

    from dare_jax.core.errors import DareError
    from dare_jax.core.threads import one_xla_thread_env

    if not 1 <= workers <= episodes:
        raise DareError(f"--workers must be between 1 and --episodes ({episodes}), got {workers}")
    bounds = np.linspace(0, episodes, workers + 1).round().astype(int)
    code = "from dare_jax.evaluation.bench import expert_worker; expert_worker()"
    with tempfile.TemporaryDirectory() as tmp:
        procs, logs = [], []
        for i in range(workers):
            args = {"maps": maps, "episodes": episodes, "max_steps": max_steps, "seed": seed, "batch": batch,
                    "first": int(bounds[i]), "stop": int(bounds[i + 1]), "cfg": (cfg or EnvConfig()).to_dict()}
            logs.append(open(f"{tmp}/worker-{i}.log", "w+"))
            procs.append(subprocess.Popen([sys.executable, "-c", code, json.dumps(args)], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, stderr=logs[-1], text=True,
                                          env=one_xla_thread_env()))

        def failed(i):
            for p in procs:
                p.kill()
            logs[i].seek(0)
            tail = logs[i].read().strip().splitlines()[-1:] or ["no output"]
            return DareError(f"bench expert: worker {i} of {workers} failed: {tail[0]}")

        try:
            for i, p in enumerate(procs):
                while (line := p.stdout.readline()) and line.strip() != "ready":
                    pass  # anything a library printed first
                if not line:
                    raise failed(i)
            for p in procs:
                p.stdin.write("go\n")
                p.stdin.flush()
            rows = []
            for i, p in enumerate(procs):
                lines = [x for x in p.stdout.read().splitlines() if x.strip()]
                if p.wait() != 0 or not lines:
                    raise failed(i)
                rows.append(json.loads(lines[-1]))
        finally:
            for p in procs:
                if p.poll() is None:
                    p.kill()
            for f in logs:
                f.close()
    wall = max(r["wall_s"] for r in rows)
    steps = sum(r["steps"] for r in rows)
    return {"workers": workers, "batch": batch, "episodes": episodes, **_timing(wall, episodes, steps),
            "mean_steps": round(steps / episodes, 1), "compile_s": round(max(r["compile_s"] for r in rows), 2),
            "per_worker": [{"episodes": r["episodes"], "wall_s": round(r["wall_s"], 2),
                            "episodes_per_hour": round(3600 * r["episodes"] / r["wall_s"], 1)} for r in rows]}
