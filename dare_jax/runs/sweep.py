"""Sweep files and their grids, shared by the DARE (``dare_jax.train.sweep``) and the
ARiADNE (``dare_jax.rl.sweep``) sweeps: parsing, the grid expansion, run names and the
summary tables."""

from __future__ import annotations

import itertools
import json
import math
import tomllib
from pathlib import Path

from dare_jax.core.errors import DareError

SWEEP_KINDS = ("dare", "ariadne")


def load_sweep(path: Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise DareError(f"sweep file {path} does not exist")
    try:
        spec = tomllib.loads(path.read_text()) if path.suffix == ".toml" else json.loads(path.read_text())
    except (ValueError, tomllib.TOMLDecodeError) as e:
        raise DareError(f"sweep file {path} cannot be parsed ({e})") from None
    if spec.get("kind", "dare") not in SWEEP_KINDS:
        raise DareError(f"sweep file {path}: unknown kind {spec['kind']!r} ({' or '.join(SWEEP_KINDS)})")
    for key in ("config", "grid") + (() if spec.get("kind") == "ariadne" else ("data",)):
        if key not in spec:
            raise DareError(f"sweep file {path} lacks {key!r}")
    if not isinstance(spec["grid"], dict) or not spec["grid"]:
        raise DareError(f"sweep file {path}: 'grid' must map field names to lists of values")
    # the values the sweep itself reads (the others are config fields, checked by the configs)
    for key, least in (("steps", 1), ("skip_maps", 0)):
        if key in spec and not _whole(spec[key], least):
            raise DareError(f"sweep file {path}: {key!r} must be a whole number >= {least}, got {spec[key]!r}")
    grid = spec["grid"]
    for v in grid.get("seed", []) if isinstance(grid.get("seed"), list) else []:
        if not _whole(v, 0):
            raise DareError(f"sweep file {path}: grid 'seed' holds {v!r}, not a whole number >= 0")
    for v in grid.get("lr", []) if isinstance(grid.get("lr"), list) else []:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise DareError(f"sweep file {path}: grid 'lr' holds {v!r}, not a positive number")
    return spec


def _whole(v, least: int) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= least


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


def sweep_folder(spec: dict, path: Path, out: Path | None = None) -> Path:
    """Where a sweep writes: ``out``, else the file's ``"out"``, else ``runs/sweeps/<file stem>``."""
    return Path(out or spec.get("out") or Path("runs/sweeps") / Path(path).stem)
