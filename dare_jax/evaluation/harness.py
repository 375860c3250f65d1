"""Evaluate planners on a map set, batched, and write results, table, chart and GIFs."""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from dare_jax.core.config import EnvConfig
from dare_jax.core.errors import DareError
from dare_jax.evaluation import report
from dare_jax.evaluation.registry import LEARNED, get_planner, planner_weights
from dare_jax.maps.sources import resolve_maps
from dare_jax.planners.rollout import rollout

PAPER_TABLE_I = {  # metres, mean and std over the paper's 100 test maps
    "nearest": (652, 76), "utility": (585, 79), "nbvp": (645, 109), "tare": (558, 67),
    "ariadne": (579, 82), "dare": (563, 71), "optimal": (499, 61),
}


def episode_keys(seed: int, n: int) -> jax.Array:
    """One key per episode, the same for every planner (paired comparison)."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))


def start_nodes(start, cfg: EnvConfig) -> np.ndarray:
    """Lattice slot each episode starts on (``start`` int[B, 2] cells), one batched call."""
    from dare_jax.graph import lattice

    s = jnp.asarray(start)
    return np.asarray(jax.vmap(lambda c: lattice.cell_to_node(c, c, cfg)[0])(s))


def run_planner(planner, free, start, cfg: EnvConfig, seed: int, batch: int, record: bool = False,
                progress: tqdm | None = None):
    """All episodes of one planner in batches. Returns per-episode arrays (and traces)."""
    n = free.shape[0]
    keys = episode_keys(seed, n)
    out = {"distance_m": [], "steps": [], "success": [], "refused": [], "overflow": []}
    traces = []
    for a in range(0, n, batch):
        b = min(n, a + batch)
        # pad the last chunk to the batch size so one compiled rollout serves all chunks
        idx = np.minimum(np.arange(a, a + batch), b - 1) if n > batch else np.arange(a, b)
        if progress is not None:  # the bar moves once a batch is done: say what it waits on
            progress.set_postfix_str(f"{planner.name}: maps {a + 1}..{b} of {n}"
                                     + (" (the first batch compiles)" if a == 0 else ""))
        st, tr = rollout(planner, keys[idx], jnp.asarray(free[idx]), jnp.asarray(start[idx]), cfg,
                         cfg.max_steps, record)
        m = b - a
        out["distance_m"].append(np.asarray(st.distance)[:m])
        out["steps"].append(np.asarray(st.steps)[:m])
        out["success"].append(np.asarray(st.done)[:m])
        out["refused"].append(np.asarray(st.refused)[:m])
        out["overflow"].append(np.asarray(st.overflow)[:m])
        if record:
            traces.append((np.asarray(tr.node)[:, :m], np.asarray(tr.plan)[:, :m]))
        if progress is not None:
            progress.update(m)
    res = {k: np.concatenate(v) for k, v in out.items()}
    return res, traces


def recorded_options(pname: str, planner_options: dict | None) -> dict:
    """The options a planner ran with, as results.json records them: those given, and for a
    learned planner the weights it loaded (its shipped file when none was given) with their
    SHA-256, so a results file names the version of the file that made it."""
    from dare_jax.train.loop import file_sha256

    opts = {k: v for k, v in (planner_options or {}).get(pname, {}).items() if v is not None}
    if pname in LEARNED:
        w = Path(planner_weights(pname, opts.get("weights")))
        opts["weights"] = str(w)
        opts["weights_sha256"] = file_sha256(w)
    return opts


def resumable(out: Path, config: dict) -> dict:
    """The planners' entries of ``out/results.json`` when it was made with ``config`` (the
    maps, seed, cap, batch, device, ...), to reuse; none when there is no such file. A file
    made with other settings is an error naming them."""
    path = Path(out) / "results.json"
    if not path.is_file():
        return {}
    try:
        old = json.loads(path.read_text())
        had = old["config"]
    except (ValueError, KeyError, TypeError) as e:
        raise DareError(f"--resume: {path} is not a results file ({type(e).__name__}: {e})") from None
    differ = sorted(k for k in set(had) | set(config) if had.get(k) != config.get(k))
    if differ:
        raise DareError(f"--resume: {path} was made with other settings ({', '.join(differ)}); "
                        f"leave out --resume to start afresh, or choose another --out")
    return old.get("planners", {})


def evaluate(planners: list[str], maps: str, out: Path, cfg: EnvConfig, seed: int = 0,
             limit: int | None = None, batch: int = 64, gif: bool = False, gif_limit: int | None = None,
             versus: str | None = None, planner_options: dict | None = None, skip: int = 0,
             resume: bool = False) -> dict:
    """Every planner on the maps, with the same keys (a paired comparison); ``out`` gets
    results.json, table.md and distances.png after each planner. ``resume``: a planner that
    ``out/results.json`` already holds, for the same settings, maps, options and weights
    (and with its GIFs, when asked for), is taken from it instead of run again; the file's
    other planners are kept."""
    if not planners:
        raise DareError("no planners given")
    planner_objs = {p: get_planner(p, cfg, **(planner_options or {}).get(p, {})) for p in planners}
    names, free, start = resolve_maps(maps, cfg, limit, skip=skip)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = {"planners": {}, "config": {
        "env": cfg.to_dict(), "maps": maps, "skip_maps": skip, "n_maps": len(names), "seed": seed,
        "max_steps": cfg.max_steps,
        "batch": batch, "device": jax.devices()[0].device_kind, "jax": jax.__version__,
    }}
    if versus is not None and versus not in planners:
        raise DareError(f"--versus {versus!r} is not among the planners {', '.join(planners)}")
    done = resumable(out, json.loads(json.dumps(results["config"]))) if resume else {}
    # every planner of the file stays in it until it is run again (each entry names the
    # options it ran with): a stop while another planner runs loses none of them
    results["planners"].update(done)
    total = len(names) * len(planners)
    stale = False  # planners taken from the file since the tables were last written
    with tqdm(total=total, desc="episodes", unit="ep", dynamic_ncols=True) as bar:
        for pname, planner in planner_objs.items():
            prior = done.get(pname)
            if prior is not None and prior.get("options") == json.loads(json.dumps(recorded_options(
                    pname, planner_options))) and [e["map"] for e in prior.get("episodes", [])] == list(names) \
                    and (not gif or (out / "gifs" / pname).is_dir()):
                bar.update(len(names))
                stale = True
                continue
            t0 = time.perf_counter()
            res, traces = run_planner(planner, free, start, cfg, seed, min(batch, len(names)), gif, bar)
            wall = time.perf_counter() - t0
            if res["overflow"].any():
                bad = [names[i] for i in np.nonzero(res["overflow"])[0][:5]]
                raise DareError(f"{pname}: more frontier points than max_frontiers={cfg.max_frontiers} on "
                                f"{', '.join(bad)}; rerun with a larger --max-frontiers")
            d = res["distance_m"]
            opts = recorded_options(pname, planner_options)
            results["planners"][pname] = {
                "description": planner.description, "options": opts,
                "mean_m": float(d.mean()), "std_m": float(d.std()),
                "success_rate": float(res["success"].mean()),
                # an episode that did not finish ran into the step cap: its distance is not
                # "distance to finish", and the table and chart say how many there are
                "capped": int((~res["success"]).sum()),
                "mean_steps": float(res["steps"].mean()),
                "refused_actions": int(res["refused"].sum()),
                "wall_s": round(wall, 2), "episodes_per_s": round(len(names) / wall, 3),
                "paper_m": PAPER_TABLE_I.get(pname),
                "episodes": [{"map": names[i], "distance_m": round(float(d[i]), 3), "steps": int(res["steps"][i]),
                              "success": bool(res["success"][i]), "capped": not bool(res["success"][i])} for i in range(len(names))],
            }
            if gif:
                _write_gifs(out / "gifs" / pname, names, free, start, traces, cfg, gif_limit, pname)
            report.finish(results, out, versus=versus)  # after every planner: partial results survive
            stale = False
    if stale:  # the last planners came from the file: their tables, with the comparisons anew
        report.finish(results, out, versus=versus)
    return results


def _write_gifs(folder: Path, names, free, start, traces, cfg, gif_limit, planner: str):
    from dare_jax.evaluation.viz import episode_frames, write_gif

    nodes = np.concatenate([t[0] for t in traces], axis=1)
    plans = np.concatenate([t[1] for t in traces], axis=1)
    n = len(names) if gif_limit is None else min(gif_limit, len(names))
    s0 = start_nodes(start[:n], cfg)
    for i in range(n):
        seq = np.concatenate([[int(s0[i])], nodes[:, i]])
        moved = np.nonzero(np.diff(seq) != 0)[0]
        t_end = int(moved[-1]) + 2 if len(moved) else 1
        seq = seq[:t_end]
        # frame t shows the robot at seq[t] and the plan it chose there (trace row t)
        plan = np.concatenate([plans[: t_end - 1, i], np.full((1, plans.shape[2]), -1)], axis=0)
        frames = episode_frames(free[i], start[i], seq, plan, cfg, planner=planner, map_name=names[i])
        write_gif(folder / f"{Path(names[i]).stem}.gif", frames)
