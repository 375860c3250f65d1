"""Join evaluation runs on the same maps into one results.json / table.md / chart.

    .venv/bin/python experiments/combine_results.py [--versus PLANNER] OUT RUN_A/results.json RUN_B/results.json ...

Planners of later files replace those of earlier ones; runs must share maps and seed.
``--versus`` names the planner every other is compared with (default: TARE Local).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dare_jax.evaluation import report  # noqa: E402


def main(argv: list[str]) -> None:
    versus = None
    if "--versus" in argv:
        i = argv.index("--versus")
        versus = argv[i + 1]
        argv = argv[:i] + argv[i + 2:]
    if len(argv) < 3:
        raise SystemExit(__doc__)
    out, files = Path(argv[1]), [Path(a) for a in argv[2:]]
    runs = [json.loads(f.read_text()) for f in files]
    base = runs[0]
    key = lambda r: (r["config"]["maps"], r["config"].get("skip_maps", 0), r["config"]["n_maps"],  # noqa: E731
                     r["config"]["seed"], r["config"]["max_steps"])
    for f, r in zip(files[1:], runs[1:]):
        if key(r) != key(base):
            raise SystemExit(f"{f}: different maps/skip/seed/step cap than {files[0]}: {key(r)} vs {key(base)}")
        base["planners"].update(r["planners"])
    base["config"]["combined_from"] = [str(f) for f in files]
    out.mkdir(parents=True, exist_ok=True)
    report.finish(base, out, versus)
    print((out / "table.md").read_text())


if __name__ == "__main__":
    main(sys.argv)
