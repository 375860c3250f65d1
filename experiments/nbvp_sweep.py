"""NBVP's settings against the paper's distance: a grid of tree sizes and gain discounts.

    .venv/bin/python experiments/nbvp_sweep.py OUT [--maps DIR] [--first 100] [--n 100] [--seed 0]
        [--lam 0.05,0.1,0.25,0.5] [--tree 48,96] [--batch 50]

Runs NBVP (``dare_jax.planners.nbvp``: gain = utility * exp(-lambda * path cost), summed along
the branch) for every (lambda, tree size) on maps FIRST .. FIRST+N-1 of the folder (string
order; the default, maps 100-199, are the tuning maps beside the first 100 evaluation
stand-ins), one seed, the 256-step cap. Writes OUT/sweep.json (per setting: mean, std,
success, mean steps, and every episode's distance) and OUT/sweep.md, and resumes: a
setting already in sweep.json is not run again.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from dare_jax.core.config import STEP_CAP, EnvConfig  # noqa: E402
from dare_jax.evaluation.harness import run_planner  # noqa: E402
from dare_jax.maps.sources import dare_maps_dir, resolve_maps  # noqa: E402
from dare_jax.planners import get_planner  # noqa: E402
from dare_jax.runs.runtime import enable_compilation_cache  # noqa: E402

PAPER_NBVP_M = 645.0


def main(argv: list[str]) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--maps", type=Path, default=None)
    ap.add_argument("--first", type=int, default=100)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--lam", default="0.05,0.1,0.25,0.5")
    ap.add_argument("--tree", default="48,96")
    ap.add_argument("--batch", type=int, default=50)
    a = ap.parse_args(argv)
    enable_compilation_cache()
    cfg = EnvConfig(max_steps=STEP_CAP)
    names, free, start = resolve_maps(str(a.maps or dare_maps_dir()), cfg, a.first + a.n)
    names, free, start = names[a.first:], free[a.first:], start[a.first:]
    if len(names) < a.n:
        raise SystemExit(f"--first {a.first} --n {a.n}: the folder has {len(names) + a.first} maps")
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / "sweep.json"
    rows = json.loads(path.read_text()) if path.is_file() else []
    done = {(r["lam"], r["tree_size"]) for r in rows}
    for tree in [int(x) for x in a.tree.split(",")]:
        for lam in [float(x) for x in a.lam.split(",")]:
            if (lam, tree) in done:
                continue
            t0 = time.perf_counter()
            res, _ = run_planner(get_planner("nbvp", cfg, lam=lam, tree_size=tree), free, start, cfg, a.seed,
                                 min(a.batch, len(names)))
            d = res["distance_m"]
            rows.append({"lam": lam, "tree_size": tree, "mean_m": float(d.mean()), "std_m": float(d.std()),
                         "success_rate": float(res["success"].mean()), "mean_steps": float(res["steps"].mean()),
                         "vs_paper": float(d.mean() / PAPER_NBVP_M - 1), "wall_s": round(time.perf_counter() - t0, 1),
                         "maps": f"{a.first}..{a.first + a.n - 1}", "seed": a.seed,
                         "distance_m": [round(float(x), 3) for x in d]})
            path.write_text(json.dumps(rows, indent=1))  # after every setting: a rerun resumes
            r = rows[-1]
            print(f"lambda {lam:g} tree {tree}: {r['mean_m']:.1f} m ({100 * r['vs_paper']:+.1f}% vs the paper's "
                  f"{PAPER_NBVP_M:.0f}), success {100 * r['success_rate']:.0f}%, {r['wall_s']:.0f} s", flush=True)
    lines = [f"NBVP on maps {rows[0]['maps']}, seed {rows[0]['seed']}, step cap {STEP_CAP}.", "",
             "| lambda (1/m) | tree nodes | distance (m) | vs paper 645 m | success | steps |", "|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["tree_size"], r["lam"])):
        lines.append(f"| {r['lam']:g} | {r['tree_size']} | {r['mean_m']:.1f} ± {r['std_m']:.1f} | "
                     f"{100 * r['vs_paper']:+.1f}% | {100 * r['success_rate']:.0f}% | {r['mean_steps']:.1f} |")
    (a.out / "sweep.md").write_text("\n".join(lines) + "\n")
    best = min(rows, key=lambda r: abs(r["mean_m"] - PAPER_NBVP_M))
    print("\n".join(lines) + f"\n\nclosest to the paper: lambda {best['lam']:g}, tree {best['tree_size']}"
          f" ({np.round(best['mean_m'], 1)} m)")


if __name__ == "__main__":
    main(sys.argv[1:])
