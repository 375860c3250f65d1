"""``dare-jax sweep FILE``: a grid of training runs; runs that share shapes train together.

A sweep file (JSON, or TOML with the same keys)::

    {"config": "cpu", "data": ["corpora/train"], "out": "runs/sweeps/lr", "steps": 2000,
     "overrides": {"val_every": 250},                      # optional, for every run
     "grid": {"lr": [1e-4, 3e-4, 1e-3], "seed": [0, 1],    # vmapped: one jit for all six
              "batch_size": [32, 64]}}                     # shape-changing: groups in turn

``lr`` and ``seed`` vary inside one vmapped train step (the runs of a group also share
their batches: data order follows the group's first seed); any other ModelConfig /
TrainConfig field in the grid makes separate groups run one after another. Each run gets
``OUT/<name>`` (a normal RUN folder: export, evaluate and resume work on it) and the
sweep writes ``OUT/summary.json`` and ``OUT/summary.md``. Rerunning resumes. A file with
``"kind": "ariadne"`` sweeps ``train-rl`` runs instead (``dare_jax.rl.sweep``).
"""

from __future__ import annotations

import itertools
import json
import tomllib
from pathlib import Path

from dare_jax.errors import DareError
from dare_jax.model.config import preset
from dare_jax.train.loop import RunSpec, train

VMAPPED = ("lr", "seed")


def load_sweep(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise DareError(f"sweep file {path} does not exist")
    try:
        spec = tomllib.loads(path.read_text()) if path.suffix == ".toml" else json.loads(path.read_text())
    except (ValueError, tomllib.TOMLDecodeError) as e:
        raise DareError(f"sweep file {path} cannot be parsed ({e})") from None
    for key in ("config", "grid") + (() if spec.get("kind") == "ariadne" else ("data",)):
        if key not in spec:
            raise DareError(f"sweep file {path} lacks {key!r}")
    if not isinstance(spec["grid"], dict) or not spec["grid"]:
        raise DareError(f"sweep file {path}: 'grid' must map field names to lists of values")
    return spec


def run_name(point: dict) -> str:
    return ",".join(f"{k}={v}" for k, v in sorted(point.items()))


def grid_points(spec: dict) -> tuple[list[str], list[dict]]:
    """(sorted grid keys, every point of the grid as {key: value}) of a sweep file."""
    grid = spec["grid"]
    keys = sorted(grid)
    for k in keys:
        if not isinstance(grid[k], list) or not grid[k]:
            raise DareError(f"sweep grid {k!r} must be a non-empty list")
    return keys, [dict(zip(keys, vals)) for vals in itertools.product(*(grid[k] for k in keys))]


def write_summary(out: Path, summary: list[dict], cols: list[str], rank) -> None:
    """OUT/summary.json (rows in grid order) and OUT/summary.md (``cols``, sorted by ``rank``)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for row in sorted(summary, key=rank):
        lines.append("| " + " | ".join(f"{row[c]:.5g}" if isinstance(row[c], float) else str(row[c]) for c in cols) + " |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")


def run_sweep(path: Path, out: Path | None = None, progress: bool = True) -> list[dict]:
    spec = load_sweep(path)
    out = Path(out or spec.get("out") or Path("runs/sweeps") / Path(path).stem)
    if spec.get("kind", "dare") == "ariadne":
        from dare_jax.rl.sweep import run_rl_sweep

        return run_rl_sweep(spec, out, progress)
    if spec.get("kind", "dare") != "dare":
        raise DareError(f"sweep file {path}: unknown kind {spec['kind']!r} (dare or ariadne)")
    mc, tc = preset(spec["config"])
    keys, points = grid_points(spec)
    groups: dict[str, list[dict]] = {}
    for p in points:
        shape_key = run_name({k: v for k, v in p.items() if k not in VMAPPED})
        groups.setdefault(shape_key, []).append(p)
    base = dict(spec.get("overrides", {}))
    summary = []
    for shape_key, pts in groups.items():
        overrides = {**base, **{k: v for k, v in pts[0].items() if k not in VMAPPED}}
        runs = [RunSpec(out / run_name(p), int(p.get("seed", 0)), float(p.get("lr", tc.lr))) for p in pts]
        resume = all((r.out / "config.json").is_file() for r in runs)
        res = train(spec["config"], [Path(d) for d in spec["data"]], runs, steps=spec.get("steps"), resume=resume,
                    overrides=overrides, rollout_maps=spec.get("rollout_maps"), progress=progress)
        for p, r in zip(pts, res):
            summary.append({**p, "group": shape_key or "-", **r})
    write_summary(out, summary, keys + ["val_loss", "val_hop_acc", "step", "samples_seen", "wall_s"],
                  lambda r: r["val_loss"])
    return summary
