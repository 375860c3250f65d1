"""Statistics of paired planner comparisons (the paper's DARE vs TARE Local test)."""

from __future__ import annotations

import math

import numpy as np
from scipy import stats


def paired_comparison(a: np.ndarray, b: np.ndarray) -> dict:
    """Planner A against planner B on the same maps (distances, lower is better).

    ``win_rate``: fraction of maps where A is strictly shorter (ties count half);
    ``p_value``: one-tailed paired t-test of H1 "A's mean distance < B's".
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1 or len(a) == 0:
        raise ValueError(f"paired comparison needs two equal non-empty 1-D arrays, got {a.shape} and {b.shape}")
    wins = float(np.mean((a < b) + 0.5 * (a == b)))
    if len(a) < 2 or np.allclose(a - b, (a - b)[0]):
        p = float("nan") if np.allclose(a, b) else (0.0 if (a - b)[0] < 0 else 1.0)
        t = float("nan")
    else:
        res = stats.ttest_rel(a, b, alternative="less")
        t, p = float(res.statistic), float(res.pvalue)
    return {"win_rate": wins, "t": t, "p_value": p, "mean_diff_m": float(np.mean(a - b)), "n": int(len(a))}


def seed_averaged_comparison(a: np.ndarray, b: np.ndarray) -> dict:
    """Planner (or weight file) A against B on the same maps over several evaluation seeds.

    ``a``: [seeds_a, maps] and ``b``: [seeds_b, maps] distances (one row per ``evaluate --seed``;
    a stochastic policy's sampling noise is what the seeds vary). Each map's distance is averaged
    over its seeds, then compared as in ``paired_comparison``. ``se_m``: standard error of the mean
    difference; ``seed_means_*``: the 100-map means seed by seed, whose spread is how much one
    evaluation of that planner moves with the seed alone; ``diff_quantiles_m``: the 10/25/50/75/90%
    points of the map-by-map difference (a broad gap moves the median, a few bad maps only the tail).
    """
    a = np.atleast_2d(np.asarray(a, np.float64))
    b = np.atleast_2d(np.asarray(b, np.float64))
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or a.shape[1] < 2:
        raise ValueError(f"seed-averaged comparison needs [seeds, maps] arrays on the same >= 2 maps, "
                         f"got {a.shape} and {b.shape}")
    a_maps, b_maps = a.mean(0), b.mean(0)
    d = a_maps - b_maps
    out = paired_comparison(a_maps, b_maps)
    out.update(se_m=float(d.std(ddof=1) / math.sqrt(len(d))), mean_a_m=float(a.mean()), mean_b_m=float(b.mean()),
               seeds_a=int(a.shape[0]), seeds_b=int(b.shape[0]),
               seed_means_a_m=[float(x) for x in a.mean(1)], seed_means_b_m=[float(x) for x in b.mean(1)],
               diff_quantiles_m={f"{q}%": float(np.percentile(d, q)) for q in (10, 25, 50, 75, 90)})
    return out


def gap(mean: float, ref_mean: float) -> float:
    """Relative gap of a mean distance to a reference planner's (0.128 = 12.8% longer)."""
    return float(mean / ref_mean - 1.0) if ref_mean > 0 and math.isfinite(ref_mean) else float("nan")


def path_anatomy(seq, lattice_w: int, node_resolution: float) -> dict:
    """Split a path through lattice slots ``seq`` (start first) into hops that reach a node
    for the first time and hops back onto a visited one (``revisit``); a repeated slot (a
    refused or finished step) is no hop. ``reversals``: hops straight back to the slot of
    two moves before (A -> B -> A)."""
    seq = [int(s) for s in np.asarray(seq).reshape(-1)]
    if not seq:
        raise ValueError("path_anatomy needs a path with at least its start slot")
    seen = {seq[0]}
    moves = [seq[0]]
    new_m = back_m = 0.0
    new_n = back_n = reversals = 0
    for a, b in zip(seq[:-1], seq[1:]):
        if a == b:
            continue
        (ia, ja), (ib, jb) = divmod(a, lattice_w), divmod(b, lattice_w)
        length = math.hypot(ib - ia, jb - ja) * node_resolution
        if b in seen:
            back_n += 1
            back_m += length
        else:
            new_n += 1
            new_m += length
            seen.add(b)
        reversals += int(len(moves) >= 2 and moves[-2] == b)
        moves.append(b)
    return {"distance_m": new_m + back_m, "new_hops": new_n, "new_m": new_m, "revisit_hops": back_n,
            "revisit_m": back_m, "reversals": reversals}
