"""Is weight file A really shorter than B? Paired comparison over several evaluation seeds.

    .venv/bin/python experiments/compare_seeds.py [--planner dare] [--vs-planner NAME] [--worst N] \
        A1/results.json A2/results.json ... --vs B1/results.json B2/results.json ...

Each side is one or more ``dare-jax evaluate`` runs of a planner on the same maps with
different ``--seed`` (the seed varies only the policy's sampling; starts come from the map
files): ``--planner`` on side A and on side B, unless ``--vs-planner`` names B's (e.g.
``--vs-planner tare``: DARE against TARE Local, each averaged over its own seeds). Every
map's distance is averaged over that side's seeds, then the two sides are compared map by
map (``stats.seed_averaged_comparison``). Prints JSON: both sides' seed-by-seed means (their
spread is the noise of a single evaluation), the mean difference A - B with its standard
error, A's win rate, the one-tailed p of "A shorter", the quantiles of the map-by-map
difference and the maps where A is longest against B (``--worst N``, default 5).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dare_jax.evaluation.stats import seed_averaged_comparison  # noqa: E402


def distances(files: list[Path], planner: str) -> tuple[list[str], np.ndarray]:
    maps, rows = None, []
    for f in files:
        try:
            res = json.loads(f.read_text())
        except OSError as e:
            raise SystemExit(f"{f}: cannot read it ({e.strerror or e})") from None
        except json.JSONDecodeError as e:
            raise SystemExit(f"{f}: not JSON ({e.msg}, line {e.lineno})") from None
        if not isinstance(res, dict) or not isinstance(res.get("planners"), dict):
            raise SystemExit(f"{f}: not a dare-jax evaluate results.json (no \"planners\")")
        if planner not in res["planners"]:
            raise SystemExit(f"{f}: no planner {planner!r} (has {', '.join(res['planners'])})")
        eps = {e["map"]: e["distance_m"] for e in res["planners"][planner]["episodes"]}
        if maps is None:
            maps = sorted(eps)
        elif sorted(eps) != maps:
            raise SystemExit(f"{f}: not the same maps as {files[0]}")
        rows.append([eps[m] for m in maps])
    return maps, np.array(rows)


def main(argv: list[str]) -> None:
    planner = "dare"
    if "--planner" in argv:
        i = argv.index("--planner")
        planner, argv = argv[i + 1], argv[:i] + argv[i + 2:]
    worst = 5
    if "--worst" in argv:
        i = argv.index("--worst")
        if i + 1 >= len(argv) or not argv[i + 1].isdigit():
            raise SystemExit("--worst takes a number of maps (0: none)")
        worst, argv = int(argv[i + 1]), argv[:i] + argv[i + 2:]
    vs_planner = planner
    if "--vs-planner" in argv:
        i = argv.index("--vs-planner")
        vs_planner, argv = argv[i + 1], argv[:i] + argv[i + 2:]
    if "--vs" not in argv:
        raise SystemExit(__doc__)
    i = argv.index("--vs")
    a_files, b_files = [Path(x) for x in argv[1:i]], [Path(x) for x in argv[i + 1:]]
    if not a_files or not b_files:
        raise SystemExit(__doc__)
    maps_a, a = distances(a_files, planner)
    maps_b, b = distances(b_files, vs_planner)
    if maps_a != maps_b:
        raise SystemExit("the two sides were evaluated on different maps")
    out = {"planner": planner, **({"vs_planner": vs_planner} if vs_planner != planner else {}),
           "maps": len(maps_a), "a": [str(f) for f in a_files], "b": [str(f) for f in b_files],
           **seed_averaged_comparison(a, b)}
    d = a.mean(0) - b.mean(0)
    out["worst_maps_m"] = {maps_a[j]: round(float(d[j]), 1) for j in np.argsort(-d, kind="stable")[:worst]}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(sys.argv)
