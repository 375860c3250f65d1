"""``bench_onboard``: milliseconds per ``OnboardPlanner.plan`` call (graph, encoder, sampler)
of a planner and of its 10-step teacher, on the same frames.

The grids come from the JAX simulator (``dare_jax.env``) on a real-size map: the robot
first follows the guidepost (greedy nearest-utility route) for ``warm_steps`` hops, then
each timed call plans on the next frame (one hop further along the route), so every call
sees a new mid-episode graph and uses the cached belief feature of the previous frame.
Both planners plan on every frame (the teacher first), so the ratio of their times is
measured under the same conditions; it is the figure that travels between CPUs.
Run with ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1`` for one core (the
variables must be set before NumPy starts; the function reports them). JAX is imported
only here (for the simulator, and to initialise weights when none are given); the
planner itself stays NumPy-only.
"""

from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from dare_jax.core.errors import DareError
from dare_jax.maps.sources import dare_maps_dir

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _fresh_weights(config: str, cfg, folder: Path, seed: int, noise_layers: int,
                   encoder_layers: int) -> tuple[Path, Path]:
    """Fresh weights of the ``config`` preset written to ``folder``: (a student keeping
    ``noise_layers`` of its noise-model layers and ``encoder_layers`` of its encoder layers,
    ``model.policy.thin_params``; the full preset)."""
    import dataclasses

    from dare_jax.core.model_config import preset
    from dare_jax.model.export import export_params
    from dare_jax.model.policy import fresh_params, thin_params

    mc, _ = preset(config)
    params = fresh_params(mc, cfg, seed)
    meta = {"note": "freshly initialised (bench)"}
    smc = dataclasses.replace(mc, noise_layers=noise_layers, enc_layers=encoder_layers)
    return (export_params(thin_params(params, mc, smc), smc, cfg, folder / "student.npz", meta=meta),
            export_params(params, mc, cfg, folder / "teacher.npz", meta=meta))


def to_grid(belief: np.ndarray) -> np.ndarray:
    """Simulator belief (-1 unknown / 0 free / 1 occupied) -> OccupancyGrid values (-1 / 0 / 100)."""
    b = np.asarray(belief)
    return np.where(b == 1, 100, b).astype(np.int8)


def guidepost_hop(graph) -> int | None:
    """Row of the first node on the onboard graph's guidepost path, None when there is none."""
    node = graph.target
    if node < 0:
        return None
    while graph.pred[node] != graph.robot:
        node = int(graph.pred[node])
    return node


# fresh weights time the student the shipped recipe makes at that size: one DDIM step, a
# quarter of the preset's noise-model layers and half of its encoder layers (the shipped
# `cpu` student keeps 1 of 4 and 2 of 4); ModelConfig field -> the share's denominator
FRESH_STUDENT_SHARE = {"noise_layers": 4, "enc_layers": 2}


def preset_layers(config: str, field: str) -> int:
    """The ``config`` preset's layers of ``field`` ("noise_layers" or "enc_layers")."""
    from dare_jax.core.model_config import preset

    return getattr(preset(config)[0], field)


def fresh_student_layers(config: str, field: str) -> int:
    """Layers of ``field`` of the fresh student ``bench_onboard`` times by default."""
    return max(1, preset_layers(config, field) // FRESH_STUDENT_SHARE[field])


# ms a call the onboard planner should stay under, one thread, per preset (the paper's
# planner takes 1.29 s a step on the robot's CPU)
TARGET_MS = {"paper": 20.0, "cpu": 4.0}


def _preset_of(mc) -> str | None:
    """The preset whose size ``mc`` is: its architecture, or a distilled student of it (fewer
    noise-model and/or encoder layers)."""
    from dare_jax.core.model_config import PRESETS

    skip = ("ddim_steps", "prediction", "dropout", "noise_layers", "enc_layers")
    arch = lambda m: {k: v for k, v in m.to_dict().items() if k not in skip}  # noqa: E731
    return next((name for name, (pm, _) in PRESETS.items()
                 if arch(pm) == arch(mc) and mc.noise_layers <= pm.noise_layers and mc.enc_layers <= pm.enc_layers),
                None)


def _summary(rows: list[dict]) -> dict:
    keys = ("graph", "encoder", "sampler", "total")
    return {"ms_per_call": {k: round(statistics.median(r[k] for r in rows), 2) for k in keys},
            "ms_per_call_mean": {k: round(statistics.fmean(r[k] for r in rows), 2) for k in keys},
            "max_total_ms": round(max(r["total"] for r in rows), 2),
            "cpu_ms_per_call": round(statistics.median(r["cpu"] for r in rows), 2)}


def bench_onboard(weights: str | None = None, config: str = "paper", map: str | None = None,
                  ddim_steps: int | None = None, warm_steps: int = 40, calls: int = 10, seed: int = 0,
                  teacher: str | None = None, teacher_steps: int = 10, votes: int | None = None,
                  noise_layers: int | None = None, encoder_layers: int | None = None) -> dict:
    """ms per ``plan()`` call split into graph update, encoder and sampler (medians over
    ``calls`` consecutive frames) of the planner of ``weights`` (fresh weights of ``config``
    size when None; ``ddim_steps`` None: the file's steps, 1 for fresh weights) and of its
    teacher on the same frames: ``teacher``'s file at its own steps, or (None) the same
    weights at ``teacher_steps``, which times a teacher of the same size. Fresh weights time
    a student with ``noise_layers`` of the preset's noise-model layers and ``encoder_layers``
    of its encoder layers (None: a quarter and a half, ``fresh_student_layers``, as the
    shipped student) against the full preset at
    ``teacher_steps``. ``votes`` None: the file's."""
    import functools

    import jax
    import jax.numpy as jnp

    from dare_jax.core.config import EnvConfig
    from dare_jax.core.weights import read_weights
    from dare_jax.env import env as E
    from dare_jax.maps.sources import resolve_maps
    from dare_jax.onboard.planner import OnboardPlanner

    cfg = EnvConfig()
    if map is None:
        default = dare_maps_dir() / "1.png"  # an authors' map when they are at hand
        map = str(default) if default.is_file() else "generated:1:0"
    names, free, start = resolve_maps(map, cfg, limit=1)
    with tempfile.TemporaryDirectory() as tmp:
        for flag, value in (("--noise-layers", noise_layers), ("--encoder-layers", encoder_layers)):
            if value is not None and (weights or teacher):
                raise DareError(f"{flag} thins fresh weights: leave out --weights and --teacher")
        path, slow_path = Path(weights) if weights else None, None  # slow_path: a fresh full-size teacher
        if weights is None and teacher is None:
            path, slow_path = _fresh_weights(
                config, cfg, Path(tmp), seed,
                noise_layers if noise_layers is not None else fresh_student_layers(config, "noise_layers"),
                encoder_layers if encoder_layers is not None else fresh_student_layers(config, "enc_layers"))
        elif weights is None:  # all its layers
            path = _fresh_weights(config, cfg, Path(tmp), seed, preset_layers(config, "noise_layers"),
                                  preset_layers(config, "enc_layers"))[0]
        t = time.perf_counter()
        planner = OnboardPlanner.from_file(path, ddim_steps=ddim_steps or (None if weights else 1), seed=seed,
                                           votes=votes)
        load_s = time.perf_counter() - t
        n_params = int(sum(a.size for a in read_weights(path)[0].values()))
        slow = OnboardPlanner.from_file(teacher, seed=seed, votes=votes) if teacher else \
            OnboardPlanner.from_file(slow_path or path, ddim_steps=teacher_steps, seed=seed, votes=votes)
    reset = jax.jit(functools.partial(E.reset, cfg=cfg))
    step = jax.jit(functools.partial(E.step, cfg=cfg))
    state = reset(jax.random.key(seed), jnp.asarray(free[0]), jnp.asarray(start[0], jnp.int32))
    res = cfg.cell_size
    origin = -np.asarray(start[0], np.float64) * res
    k = cfg.node_cells
    sx, sy = (int(v) for v in start[0])
    rows, slow_rows, hops = [], [], 0

    def call(keep: bool):
        cell = np.asarray(state.graph.cells)[int(state.node)]
        grid = to_grid(state.belief)
        pose = origin + (cell + 0.5) * res
        for p, out in ((slow, slow_rows), (planner, rows)):
            c0 = time.process_time()
            p.plan(grid, res, origin, pose)
            cpu = 1e3 * (time.process_time() - c0)
            g = p.last["graph"]
            if keep:
                out.append(dict(p.last["timings_ms"], cpu=cpu, nodes=g.n, frontiers=g.n_frontiers))
        return g

    for i in range(warm_steps + calls):
        g = call(i >= warm_steps)
        nxt = guidepost_hop(g)
        if nxt is None:
            break
        i_, j_ = g.ij[nxt]
        state, _ = step(state, jnp.int32((i_ + sy // k) * cfg.lattice_w + j_ + sx // k))
        hops += 1
    if not rows:  # the route ended before warm_steps: time the last frame again
        for _ in range(calls):
            call(True)
    mine, theirs = _summary(rows), _summary(slow_rows)
    size = _preset_of(planner.mc)
    target = TARGET_MS.get(size)
    total = mine["ms_per_call"]["total"]
    return {
        "bench": "onboard", "config": config if not weights else "from weights", "size": size,
        "weights": str(weights or "fresh"), "params": n_params,
        "ddim_steps": planner.policy.ddim_steps, "noise_layers": planner.mc.noise_layers,
        "encoder_layers": planner.mc.enc_layers, "votes": planner.votes, "map": names[0], "grid": list(free[0].shape),
        "hops_before_timing": hops - len(rows), "calls": len(rows),
        "nodes": int(statistics.median(r["nodes"] for r in rows)),
        "frontiers": int(statistics.median(r["frontiers"] for r in rows)),
        **mine,
        "teacher": {"weights": str(teacher or weights or "fresh"), "ddim_steps": slow.policy.ddim_steps,
                    "noise_layers": slow.mc.noise_layers, "encoder_layers": slow.mc.enc_layers, "votes": slow.votes,
                    **theirs},
        "speedup_vs_teacher": round(theirs["ms_per_call"]["total"] / total, 2) if total > 0 else None,
        "target_ms": target, "within_target": None if target is None else bool(total <= target),
        "load_average": [round(v, 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else None,
        "load_s": round(load_s, 2),
        "threads": {v: os.environ.get(v) for v in THREAD_VARS},
        "threads_note": "one core needs OMP/OPENBLAS/MKL_NUM_THREADS=1 set before NumPy starts"
        if any(os.environ.get(v) != "1" for v in THREAD_VARS) else "single-threaded BLAS",
        "cpu": platform.processor() or platform.machine(), "numpy": np.__version__,
    }
