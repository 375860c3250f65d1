"""Generate a demonstration corpus with the ground-truth planner, batched and resumable.

Episode ``e`` (global index) runs on map ``e % n_maps`` with key ``fold_in(seed, e)``;
with ``random_start`` its start is a free cell drawn with that key (the authors start
training episodes at random; the lattice is anchored at the start, as in the paper).
Everything about an episode follows from (arguments, e), so a killed run resumed with the
same arguments produces exactly the missing episodes, and ``--shard i/n`` splits the
index range across machines.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from dare_jax.core.config import EnvConfig
from dare_jax.core.errors import DareError
from dare_jax.core.stop import check_stop
from dare_jax.core.threads import one_xla_thread_env
from dare_jax.data.manifest import DEMOS_LEGACY_BATCH as LEGACY_BATCH
from dare_jax.data.manifest import MANIFEST, load_manifest
from dare_jax.data.reader import episode_range
from dare_jax.data.store import CorpusWriter
from dare_jax.maps.sources import resolve_maps
from dare_jax.planners import get_planner
from dare_jax.planners.rollout import rollout


def random_free_start(key: jax.Array, free: jax.Array) -> jax.Array:
    """A free cell (x, y) drawn uniformly."""
    h, w = free.shape
    flat = jax.random.categorical(key, jnp.where(free.reshape(-1), 0.0, -jnp.inf))
    return jnp.stack([flat % w, flat // w]).astype(jnp.int32)


def episode_setup(seed: int, indices: np.ndarray, free: np.ndarray, start: np.ndarray, random_start: bool):
    base = jax.random.PRNGKey(seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(indices))
    m = indices % free.shape[0]
    f = jnp.asarray(free[m])
    if random_start:
        k_start = jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys)
        s = jax.vmap(random_free_start)(k_start, f)
    else:
        s = jnp.asarray(start[m])
    return keys, f, s, m


def generate(maps: str, episodes: int, seed: int, out: Path, cfg: EnvConfig, shard: str | None = None,
             batch: int = 1, random_start: bool = True, shard_episodes: int = 64,
             planner: str = "optimal", limit_maps: int | None = None, skip_maps: int = 0,
             first_episode: int = 0, takeover: str | None = None, takeover_max: int = 64,
             load_weights=None) -> dict:
    """``skip_maps``: leave out the first maps in string order (the first 100 DARE train
    maps are the evaluation stand-in); ``limit_maps`` caps how many are used after that.

    ``first_episode`` offsets the global episode indices (a second corpus to train beside
    the first needs disjoint indices). ``takeover`` (DARE weights: an ``.npz``, or a RUN folder
    with ``load_weights=dare_jax.train.weights.load_weights``) makes a
    DAgger-style corpus: DARE drives each episode for a random 1..``takeover_max`` steps,
    the ground-truth planner finishes it, and only the ground-truth steps are stored
    (``planners.takeover``); an episode DARE finishes before the takeover is counted as
    failed with reason "finished before takeover".
    """
    names, free, start = resolve_maps(maps, cfg, limit_maps, skip=skip_maps)
    if first_episode < 0:
        raise DareError(f"--first-episode must be >= 0, got {first_episode}")
    part = episode_range(episodes, shard)
    rng = range(first_episode + part.start, first_episode + part.stop)
    meta = {"producer": "dare_jax.data.demos", "planner": planner, "maps": maps, "n_maps": len(names),
            "skip_maps": skip_maps,
            "episodes": episodes, "seed": seed, "shard": shard, "random_start": random_start,
            "max_steps": cfg.max_steps, "batch": batch}
    stored = load_manifest(out)["meta"] if (out / MANIFEST).is_file() else {}
    if stored.get("producer") == meta["producer"] and "batch" not in stored:
        # made before the batch size was recorded, at the batch size then the default
        if batch != LEGACY_BATCH:
            raise DareError(f"corpus {out} was made at --batch {LEGACY_BATCH} (its manifest predates the "
                            f"batch record); resume it with --batch {LEGACY_BATCH}")
        del meta["batch"]
    if first_episode:
        meta["first_episode"] = first_episode
    if takeover:
        meta.update(takeover=str(takeover), takeover_max=int(takeover_max))
    pl = get_planner(planner, cfg)
    if pl.version != 1:
        meta["planner_version"] = pl.version
    made_by = stored.get("planner_version", 1)  # manifests before the record: version 1
    if stored and made_by != pl.version:
        raise DareError(f"corpus {out} was made by version {made_by} of the {planner} planner, whose random "
                        f"draws differ from this one's (version {pl.version}); finish it with the dare-jax "
                        f"that started it, or start a new corpus")
    writer = CorpusWriter(out, cfg, meta, shard_episodes, resume=True)
    todo = np.array([e for e in rng if e not in writer.done_episodes], np.int64)
    if takeover:
        from dare_jax.model.planner import load_dare
        from dare_jax.planners.takeover import make_takeover

        pl = make_takeover(load_dare(takeover, cfg, load=load_weights), pl, takeover_max)
    t0 = time.perf_counter()
    kept = failed = steps_total = 0
    with writer, tqdm(total=len(rng), initial=len(rng) - len(todo), desc="episodes", unit="ep",
                      dynamic_ncols=True) as bar:
        for a in range(0, len(todo), batch):
            check_stop()  # the episodes written so far are kept; a rerun makes the rest
            idx = todo[a:a + batch]
            pad = np.concatenate([idx, np.full(batch - len(idx), idx[-1])]) if len(idx) < batch else idx
            keys, f, s, m = episode_setup(seed, pad, free, start, random_start)
            # the bar moves once a batch is done: say what it is waiting on meanwhile
            bar.set_postfix_str(f"running episodes {int(idx[0])}..{int(idx[-1])}"
                                + (" (the first batch compiles)" if a == 0 else ""))
            st, tr = rollout(pl, keys, f, s, cfg, cfg.max_steps, record_graph=True)
            g = jax.tree_util.tree_map(np.asarray, tr.graph)
            dist, nsteps, done = np.asarray(st.distance), np.asarray(st.steps), np.asarray(st.done)
            overflow = np.asarray(st.overflow)
            s_np = np.asarray(s)
            if takeover:
                from dare_jax.planners.takeover import switch_steps

                first = np.asarray(switch_steps(keys, takeover_max))
            else:
                first = np.zeros(len(pad), np.int64)
            for j, e in enumerate(idx):
                name = names[m[j]]
                t = int(nsteps[j])
                if overflow[j]:
                    raise DareError(f"episode {e} on {name}: more frontier points than max_frontiers="
                                    f"{cfg.max_frontiers}; raise it")
                t0_ = int(first[j])
                if not done[j] or t <= t0_:
                    writer.add_failed(int(e), name, t, float(dist[j]), seed=seed,
                                      reason="step cap" if not done[j] else
                                      "finished before takeover" if takeover else "no steps")
                    failed += 1
                    continue
                writer.add({"index": int(e), "map": name, "seed": seed, "start": s_np[j], "steps": t - t0_,
                            "distance_m": float(dist[j]), "success": True,
                            **{k: v[t0_:t, j] for k, v in g.items()}})
                kept += 1
                steps_total += t - t0_
            bar.update(len(idx))
            el = time.perf_counter() - t0
            bar.set_postfix(ok=kept, failed=failed, eph=f"{3600 * (kept + failed) / max(el, 1e-9):.0f}/h")
    wall = time.perf_counter() - t0
    return {"out": str(out), "episodes_run": int(len(todo)), "kept": kept, "failed": failed, "steps": steps_total,
            "wall_s": round(wall, 2), "episodes_per_hour": round(3600 * len(todo) / wall, 1) if len(todo) else None}


def run_workers(args: list[str], out: Path, workers: int) -> dict:
    """Run ``dare-jax demos ARGS --shard i/W`` in W processes (one XLA thread each), each
    into ``OUT.parts/part-i`` (resumable), then merge the parts into OUT (rebuilt from the
    parts on every run, written beside it and renamed into place)."""
    import os
    import shutil
    import subprocess
    import sys

    from dare_jax.data.store import merge_corpora

    parts_dir = out.with_name(out.name + ".parts")
    parts = [parts_dir / f"part-{i}" for i in range(workers)]
    env = one_xla_thread_env()
    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, "-m", "dare_jax", "demos", *args, "--shard", f"{i}/{workers}",
                               "--out", str(p)], env=env) for i, p in enumerate(parts)]
    codes = [p.wait() for p in procs]
    bad = [f"part {i} (exit {c})" for i, c in enumerate(codes) if c != 0]
    if bad:
        raise DareError(f"demos workers failed: {', '.join(bad)}; rerun the same command to resume")
    tmp = out.with_name(out.name + ".merging")
    if tmp.exists():
        shutil.rmtree(tmp)
    merge_corpora(parts, tmp)
    if out.exists():
        shutil.rmtree(out)
    os.replace(tmp, out)
    return {"out": str(out), "parts": [str(p) for p in parts], "workers": workers,
            "wall_s": round(time.perf_counter() - t0, 2)}
