"""Learning curves: closed-loop distance against training samples seen, one line per run.

Each ``dare-jax train`` run with ``--rollout-maps MAPS --rollout-every N --set
rollout_episodes=E`` logs, every N steps, the EMA policy driving E episodes on the first E
maps of MAPS (the paper's sampler: one DDIM sample at temperature 1). This script reads
those checks from each run's ``metrics.jsonl`` and draws distance (the finished episodes'
mean) against samples seen (steps x batch), a run's model size in its legend; a check
where some episodes did not finish is drawn hollow with its success rate beside it, one
where none did as a cross at the top.
``--reference results.json`` (an ``evaluate`` of the same maps) adds each planner's mean
over those maps as a horizontal line.

    python experiments/learning_curve.py RUN [RUN ...] [--reference outputs/lc-ref/results.json]
        [--out docs/img/learning_curve.png] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def fail(msg: str) -> None:
    print(f"learning_curve: {msg}", file=sys.stderr)
    raise SystemExit(2)


def param_count(model: dict) -> int:
    """Parameters of the DARE policy of a run's model config."""
    import jax

    from dare_jax.core.config import EnvConfig
    from dare_jax.core.model_config import ModelConfig
    from dare_jax.model.policy import count_params, fresh_params

    return count_params(jax.eval_shape(lambda: fresh_params(ModelConfig.from_dict(model), EnvConfig(), 0)))


def read_run(run: Path) -> dict:
    cfg_path, metrics = run / "config.json", run / "metrics.jsonl"
    for p in (cfg_path, metrics):
        if not p.is_file():
            fail(f"{p}: missing (is {run} a `dare-jax train` run folder?)")
    try:
        cfg = json.loads(cfg_path.read_text())
        batch = int(cfg["train"]["batch_size"])
        draws = int(cfg["train"].get("diffusion_batch", 1))
        model = cfg["model"]
    except (ValueError, KeyError, TypeError) as e:
        fail(f"{cfg_path}: not a run config ({type(e).__name__}: {e})")
    points = []
    for n, line in enumerate(metrics.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except ValueError:
            fail(f"{metrics}, line {n}: not JSON")
        if row.get("kind") == "rollout":
            points.append({"step": int(row["step"]), "samples": int(row["step"]) * batch,
                           "distance_m": row.get("rollout_distance_m"), "success": row.get("rollout_success"),
                           "episodes": int(row.get("rollout_episodes") or 0)})
    if not points:
        fail(f"{metrics}: no closed-loop checks (train with --rollout-maps and --rollout-every)")
    points.sort(key=lambda p: p["step"])
    episodes = {p["episodes"] for p in points}
    return {"run": run.name, "batch": batch, "diffusion_batch": draws, "params": param_count(model), "model": model,
            "episodes": sorted(episodes), "points": points}


def read_reference(path: Path, n: int) -> dict[str, float]:
    """Each planner's mean distance over the first ``n`` maps of an ``evaluate`` results.json."""
    try:
        res = json.loads(path.read_text())
        planners = res["planners"]
    except (OSError, ValueError, KeyError) as e:
        fail(f"{path}: not an evaluate results.json ({type(e).__name__})")
    pretty = {"optimal": "ground truth", "tare": "TARE Local", "utility": "Utility", "nearest": "Nearest",
              "nbvp": "NBVP", "ariadne": "ARiADNE"}
    out = {}
    for name, p in planners.items():
        label = pretty.get(name, name)
        if name == "dare":
            opts = p.get("options", {})
            label = f"DARE {Path(str(opts['weights'])).name}" if opts.get("weights") else "shipped DARE"
            if opts.get("votes") == 1 and opts.get("temperature") == 1.0:
                label += ", the same sampler"
        eps = p.get("episodes", [])[:n]
        done = [e["distance_m"] for e in eps if e.get("success")]
        if len(eps) < n:
            fail(f"{path}: {name} has {len(eps)} episodes, the runs' checks drove {n}")
        if done:
            out[label] = sum(done) / len(done)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--reference", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path("docs/img/learning_curve.png"))
    ap.add_argument("--json", action="store_true", help="print the curves as one line of JSON")
    args = ap.parse_args(argv)
    runs = [read_run(r) for r in args.runs]
    n_eps = {e for r in runs for e in r["episodes"]}
    if len(n_eps) != 1:
        fail(f"the runs' checks drove different numbers of episodes ({sorted(n_eps)}); compare like with like")
    n = n_eps.pop()
    ref = read_reference(args.reference, n) if args.reference else {}

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    for ri, r in enumerate(runs):
        top = 0.97 - 0.05 * ri  # where this run's checks without a finished episode sit
        xs = [p["samples"] / 1e3 for p in r["points"]]
        ys = [p["distance_m"] for p in r["points"]]
        m = r["model"]
        label = (f"{r['run']}: {r['params'] / 1e6:.2f} M params (encoder d {m['d_model']}, "
                 f"noise d {m['noise_d']})")
        if r["diffusion_batch"] > 1:
            label += f", {r['diffusion_batch']} noise draws a sample"
        if m.get("hop_loss", 0) > 0:
            label += f", hop cross-entropy x {m['hop_loss']:g}"
        line, = ax.plot(xs, ys, "-", label=label)
        for p, x, y in zip(r["points"], xs, ys):
            if y is None:  # no episode finished: a cross at the top edge
                ax.plot([x], [top], "x", color=line.get_color(), transform=ax.get_xaxis_transform())
                ax.annotate("0%", (x, top), xycoords=("data", "axes fraction"), textcoords="offset points",
                            xytext=(4, -10), fontsize=8, color=line.get_color())
                continue
            full = p["success"] is not None and p["success"] >= 1.0
            ax.plot([x], [y], "o", color=line.get_color(), mfc=line.get_color() if full else "white")
            if not full and p["success"] is not None:
                ax.annotate(f"{100 * p['success']:.0f}%", (x, y), textcoords="offset points", xytext=(4, 4),
                            fontsize=8, color=line.get_color())
    for i, (name, v) in enumerate(sorted(ref.items(), key=lambda kv: kv[1])):
        ax.axhline(v, color="grey", lw=0.8, ls=(0, (4, 2 + i)))
        ax.annotate(f"{name} {v:.0f} m", (1.0, v), xycoords=("axes fraction", "data"), xytext=(-4, 2),
                    textcoords="offset points", ha="right", fontsize=8, color="grey")
    ax.set_xlabel("training samples seen (thousands)")
    ax.set_ylabel(f"distance to finish (m), mean over {n} maps")
    ax.set_title("Closed loop against training samples (one DDIM sample, temperature 1)")
    ax.set_xlim(left=0)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), fontsize=8, ncol=1, frameon=False)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    plt.close(fig)
    summary = {"out": str(args.out), "episodes": n, "reference_m": {k: round(v, 1) for k, v in ref.items()},
               "runs": [{k: r[k] for k in ("run", "params", "batch", "diffusion_batch", "points")} for r in runs]}
    print(json.dumps(summary) if args.json else json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
