"""Write results.json, table.md and a bar chart from evaluation results."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from dare_jax.evaluation.stats import gap, paired_comparison
from dare_jax.maps.sources import shown_maps


def _dist(results, name):
    return np.array([e["distance_m"] for e in results["planners"][name]["episodes"]])


def comparisons(results: dict, versus: str | None = None) -> tuple[str | None, dict]:
    """Paired comparison of every planner against ``versus`` (default: TARE Local when present,
    else the best planner other than the ground-truth one)."""
    names = list(results["planners"])
    if versus is None:
        pool = [n for n in names if n != "optimal"]
        if "tare" in pool:
            versus = "tare"
        elif pool:
            versus = min(pool, key=lambda n: results["planners"][n]["mean_m"])
    if versus not in results["planners"]:
        return None, {}
    ref = _dist(results, versus)
    return versus, {n: paired_comparison(_dist(results, n), ref) for n in names if n != versus}


def n_capped(r: dict) -> int:
    """Episodes of one planner's results that the step cap ended before exploration finished."""
    return int(r.get("capped", sum(not e["success"] for e in r.get("episodes", []))))


def _after_skip(cfg: dict) -> str:
    """The words that name a run's left-out first maps (``--skip-maps N``): empty when none."""
    return f" after its first {cfg['skip_maps']}" if cfg.get("skip_maps") else ""


def markdown_table(results: dict, versus: str | None = None) -> str:
    p = results["planners"]
    opt = p.get("optimal", {}).get("mean_m")
    versus, comp = comparisons(results, versus)
    cfg = results["config"]
    lines = [f"Maps: `{shown_maps(str(cfg['maps']))}` ({cfg['n_maps']} maps{_after_skip(cfg)}), step cap {cfg['max_steps']}, seed {cfg['seed']}.", ""]
    head = "| planner | distance (m) | success | steps | gap to optimal | paper (m) |"
    sep = "|---|---|---|---|---|---|"
    if versus:
        head += f" win rate vs {versus} | p (one-tailed, < {versus}) |"
        sep += "---|---|"
    lines += [head, sep]
    for name, r in p.items():
        g = f"{100 * gap(r['mean_m'], opt):+.1f}%" if opt else "n/a"
        paper = f"{r['paper_m'][0]} ± {r['paper_m'][1]}" if r.get("paper_m") else "-"
        capped = f" ({n_capped(r)} capped)" if n_capped(r) else ""
        row = (f"| {name} | {r['mean_m']:.1f} ± {r['std_m']:.1f}{capped} | {100 * r['success_rate']:.0f}% | "
               f"{r['mean_steps']:.1f} | {g} | {paper} |")
        if versus:
            if name == versus:
                row += " - | - |"
            else:
                c = comp[name]
                pv = "n/a" if math.isnan(c["p_value"]) else f"{c['p_value']:.3g}"
                row += f" {100 * c['win_rate']:.0f}% | {pv} |"
        lines.append(row)
    if any(n_capped(r) for r in p.values()):
        lines += ["", f"Capped: episodes that reached the step cap ({cfg['max_steps']}) before exploration finished; "
                  "their distance is where they stopped, not the distance to finish, so the means that "
                  "include them are not comparable (rerun with a larger `--max-steps`)."]
    return "\n".join(lines) + "\n"


def bar_chart(results: dict, path: Path) -> None:
    """Distance per planner beside the paper's (capped episodes counted above the bars), and
    each planner's success rate (episodes that finished exploring within the step cap)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = results["planners"]
    names = list(p)
    x = np.arange(len(names))
    fig, (ax, ax_s) = plt.subplots(1, 2, figsize=(1.9 * len(names) + 3, 3.6),
                                   gridspec_kw={"width_ratios": [3, 1.4]})
    mean = np.array([p[n]["mean_m"] for n in names])
    std = np.array([p[n]["std_m"] for n in names])
    ax.bar(x - 0.2, mean, 0.4, yerr=std, label="dare-jax", color="#3b6fb6", capsize=3)
    paper = [p[n]["paper_m"][0] if p[n].get("paper_m") else np.nan for n in names]
    perr = [p[n]["paper_m"][1] if p[n].get("paper_m") else np.nan for n in names]
    ax.bar(x + 0.2, paper, 0.4, yerr=perr, label="paper Table I", color="#bbbbbb", capsize=3)
    for i, n in enumerate(names):
        if n_capped(p[n]):
            ax.annotate(f"{n_capped(p[n])} capped", (x[i] - 0.2, mean[i] + std[i]), xytext=(0, 3),
                        textcoords="offset points", ha="center", fontsize=7, color="#b03030")
    ax.set_xticks(x, names)
    ax.set_ylabel("travel distance to finish (m)")
    ax.set_title(f"{results['config']['n_maps']} maps: {shown_maps(str(results['config']['maps']))}"
                 f"{_after_skip(results['config'])}, step cap {results['config']['max_steps']}", fontsize=9)
    ax.legend(fontsize=8)
    rate = [100 * p[n]["success_rate"] for n in names]
    ax_s.bar(x, rate, 0.6, color=["#3b6fb6" if r == 100 else "#b03030" for r in rate])
    for i, r in enumerate(rate):
        ax_s.annotate(f"{r:.0f}%", (x[i], r), xytext=(0, 2), textcoords="offset points", ha="center", fontsize=7)
    ax_s.set_xticks(x, names, rotation=45, ha="right", fontsize=8)
    ax_s.set_ylim(0, 112)
    ax_s.set_ylabel("success (finished within the cap, %)", fontsize=8)
    ax_s.set_title("success", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def finish(results: dict, out: Path, versus: str | None = None) -> None:
    out = Path(out)
    v, comp = comparisons(results, versus)
    results["comparisons"] = {"versus": v, "planners": comp}
    tmp = out / "results.json.tmp"
    tmp.write_text(json.dumps(results, indent=1))
    tmp.replace(out / "results.json")  # whole or not at all: `evaluate --resume` reads it back
    (out / "table.md").write_text(markdown_table(results, versus))
    bar_chart(results, out / "distances.png")
