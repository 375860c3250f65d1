"""``dare-jax bench ...``: throughput of the environment, the planners, training and inference.

Each prints one JSON object (``--json``: on one line). ``one_thread`` is what ``bench
onboard`` needs before NumPy loads; the command table runs it ahead of the JAX set-up.
"""

from __future__ import annotations

import json
import os
import sys
from typing import Annotated

import tyro

from dare_jax.core.config import STEP_CAP
from dare_jax.core.jsonsafe import finite_or_none

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def emit(res: dict, json_out: bool) -> None:
    """Print a bench's result with the malloc it ran on (``allocator``: tcmalloc or system)."""
    from dare_jax.runs.runtime import allocator_in_use

    res = {**res, "allocator": allocator_in_use()}
    print(json.dumps(finite_or_none(res), indent=None if json_out else 2))


def env(batch: tuple[int, ...] = (1, 64, 512), steps: int = 20,
        json_out: Annotated[bool, tyro.conf.arg(name="json")] = False,
        maps: str = "generated:512:0", seed: int = 0, repeats: int = 3) -> None:
    """Batched env step (sensor + frontiers + graph + observation) throughput.

    Args:
        repeats: timed runs of the same steps at each batch size; the fastest is the headline
            (a shared machine's noise only ever slows a run), all are listed.
    """
    from dare_jax.evaluation.bench import bench_env as run

    res = run(batch_sizes=batch, steps=steps, maps=maps, seed=seed, repeats=repeats)
    emit(res, json_out)


def planners(planners: str = "nearest,utility,nbvp,tare", batch: int = 64, maps: str = "generated:64:0",
             max_steps: int = STEP_CAP, seed: int = 0,
             json_out: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """Episodes per second per planner at one batch, beside the graph step alone."""
    from dare_jax.evaluation.bench import bench_planners as run

    res = run(planners=tuple(p for p in planners.split(",") if p), batch=batch, maps=maps,
              max_steps=max_steps, seed=seed)
    emit(res, json_out)


def expert(maps: str = "generated:16:0", batch: tuple[int, ...] = (1, 16), episodes: int = 32,
           max_steps: int = STEP_CAP, seed: int = 0, workers: int | None = None,
           json_out: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """Ground-truth planner: episodes per hour and seconds per planning step, batched and over workers.

    At each batch size, in batches as ``demos`` runs them and, beside that, streamed (a slot
    refilled as its episode ends); then the same episodes split over ``--workers``
    single-threaded processes side by side at batch 1, as ``demos --workers`` runs them.
    The headline is the fastest of these.

    Args:
        maps: the maps (a folder, a file or ``generated:N:SEED``), taken in turn by the episodes.
        batch: batch sizes, each timed on the same episodes.
        episodes: episodes timed at each batch size, in batches and then streamed.
        max_steps: the step cap of an episode.
        seed: the episodes' keys.
        workers: processes side by side (default: the cores this process may use; 1: none).
    """
    from dare_jax.core.errors import DareError
    from dare_jax.core.threads import available_cores
    from dare_jax.evaluation.bench import bench_expert_workers, bench_stream

    if episodes < max(batch):
        raise DareError(f"--episodes ({episodes}) must be at least the largest --batch ({max(batch)})")
    workers = available_cores() if workers is None else workers  # the flag table checks >= 1
    rows = []
    for b in batch:
        res = bench_stream("optimal", batch=b, episodes=episodes, maps=maps, max_steps=max_steps, seed=seed)
        rows.append({"batch": b, "workers": 1, **res["batched"], "streamed": res["streamed"],
                     "streamed_speedup": res["speedup"], "mean_steps": res["mean_steps"],
                     "success_rate": res["success_rate"], "compile_s": res["compile_s"]})
    par = None
    if workers > 1:
        par = bench_expert_workers(min(workers, episodes), 1, episodes, maps, max_steps, seed)
    best = max(rows + ([par] if par else []), key=lambda r: r["episodes_per_hour"])
    out = {"benchmark": "expert", "device": res["device"], "maps": maps, "episodes": episodes,
           "episodes_per_hour": best["episodes_per_hour"], "s_per_planning_step": best["s_per_planning_step"],
           "best_batch": best["batch"], "best_workers": best["workers"], "mean_steps": best["mean_steps"],
           "results": rows, "workers": par,
           "authors_reference": {"episodes_per_hour_two_processes": 69, "s_per_planning_step": 1.25}}
    emit(out, json_out)


def rl(config: str = "cpu", n_envs: tuple[int, ...] = (8, 64), iters: int = 5, maps: str | None = None,
       seed: int = 0, pre_iters: int = 10, json_out: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """ARiADNE training throughput: env steps/s of a collect + SAC-update iteration, and of collection alone.

    The iteration is timed with packed nodes and, beside it, the lattice layout; after
    ``--pre-iters`` untimed collection iterations."""
    from dare_jax.rl.bench import bench_rl as run

    emit(run(config, n_envs, iters, maps, seed, pre_iters), json_out)


def one_thread() -> None:
    """One BLAS / OpenMP thread: the OMP/OpenBLAS/MKL variables set to 1 (read when NumPy loads its
    BLAS), and threadpoolctl's limit where NumPy has loaded already."""
    for var in THREAD_VARIABLES:
        os.environ[var] = "1"
    if "numpy" in sys.modules:
        from threadpoolctl import threadpool_limits

        threadpool_limits(1)


def onboard(weights: str | None = None, config: str = "paper",
            map_spec: Annotated[str | None, tyro.conf.arg(name="map")] = None,
            ddim_steps: int | None = None, teacher: str | None = None, teacher_steps: int = 10,
            votes: int | None = None, noise_layers: int | None = None, encoder_layers: int | None = None,
            calls: int = 10, seed: int = 0,
            json_out: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """The NumPy onboard planner: ms per plan() call (graph update, encoder, sampler), one thread.

    Times the planner of ``--weights`` and its 10-step teacher on the same frames:
    ``--teacher FILE``, or the same weights at ``--teacher-steps``. Unset, fresh ``--config``
    weights: a student as the shipped one is made (one DDIM step, a quarter of the preset's
    noise-model layers and half of its encoder layers; ``--noise-layers``, ``--encoder-layers``)
    against the full preset at ``--teacher-steps``. The JSON holds both, the
    speed-up and the preset's target (paper 20 ms, cpu 4 ms). Sets OMP/OpenBLAS/MKL threads
    to 1 before NumPy loads its BLAS (run it in a fresh process).

    Args:
        weights: the planner's weights (unset: fresh weights of ``--config``).
        config: the model size of fresh weights.
        map_spec: the map the frames come from (unset: the authors' map 1, else a generated one).
        ddim_steps: the planner's DDIM steps (unset: the file's; 1 for fresh weights).
        teacher: the teacher's weights (unset: ``--weights`` at ``--teacher-steps``).
        teacher_steps: the DDIM steps of the teacher when it is ``--weights``'s model.
        votes: samples per plan for both (unset: each file's).
        noise_layers: with fresh weights, the student's noise-model layers of the preset's (as
            ``distill --noise-layers``; unset: a quarter, as the shipped student; the preset's
            own count: a full-size student), timed against the full preset's teacher.
        encoder_layers: with fresh weights, the student's encoder layers of the preset's (as
            ``distill --encoder-layers``; unset: half, as the shipped student).
        calls: timed frames.
        seed: seed of the weights and the sampling.
        json_out: one line of JSON.
    """
    from dare_jax.evaluation.onboard_bench import bench_onboard as run

    res = run(weights=weights, config=config, map=map_spec, ddim_steps=ddim_steps, calls=calls, seed=seed,
              teacher=teacher, teacher_steps=teacher_steps, votes=votes, noise_layers=noise_layers,
              encoder_layers=encoder_layers)
    res["threads"] = {v: os.environ.get(v) for v in THREAD_VARIABLES}
    emit(res, json_out)


def train(config: str = "paper", batch: int = 32, steps: int = 5, data: str | None = None, seed: int = 0,
          diffusion_batch: int = 1, hop_loss: float = 0.0,
          json_out: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """Samples/s of the full train step (forward, backward, AdamW, EMA) on this machine.

    Args:
        diffusion_batch: noise draws per encoded sample (``TrainConfig.diffusion_batch``).
        hop_loss: weight of the hop head's cross-entropy (``ModelConfig.hop_loss``; 0: no head).
    """
    from dare_jax.train.bench import bench_train as run

    emit(run(config, batch, steps, data, seed, diffusion_batch, hop_loss), json_out)


def infer(config: str = "paper", batch: tuple[int, ...] = (1, 256), ddim_steps: int = 10, seed: int = 0,
          json_out: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """One planning call through jit (new-frame encoder + DDIM), batch 1 and 256."""
    from dare_jax.train.bench import bench_infer as run

    emit(run(config, batch, ddim_steps, seed=seed), json_out)
