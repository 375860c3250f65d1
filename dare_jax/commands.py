"""Commands of the pipeline stages after the environment (registered into the CLI)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import tyro

from dare_jax.errors import DareError


def evaluate(planners: str = "nearest,utility", maps: str = "generated:16:0", out: Path = Path("outputs/eval"),
             limit: int | None = None, max_steps: int = 128, seed: int = 0, batch: int = 64,
             gif: bool = False, gif_limit: int | None = None, versus: str | None = None,
             max_frontiers: int | None = None) -> None:
    """Evaluate planners on a map set: results.json, table.md, distances.png (and GIFs)."""
    from dare_jax.cli import _setup_jax

    _setup_jax()
    import dataclasses

    from dare_jax.config import EnvConfig
    from dare_jax.evaluation.harness import evaluate as run

    names = [p.strip() for p in planners.split(",") if p.strip()]
    if max_steps <= 0:
        raise DareError(f"--max-steps must be positive, got {max_steps}")
    cfg = EnvConfig(max_steps=max_steps)
    if max_frontiers:
        cfg = dataclasses.replace(cfg, max_frontiers=max_frontiers)
    run(names, maps, out, cfg, seed=seed, limit=limit, batch=batch, gif=gif, gif_limit=gif_limit, versus=versus)
    print((out / "table.md").read_text())
    print(f"wrote {out}/results.json, table.md, distances.png" + (", gifs/" if gif else ""))


def demo(out: Path = Path("outputs/demo"), n_maps: int = 8, seed: int = 0,
         planners: str = "nearest,utility") -> None:
    """The main job on an embedded default: generated maps, batched exploration, table, PNG, GIF."""
    from dare_jax.cli import _setup_jax

    _setup_jax()
    from dare_jax.demo import run_demo

    run_demo(out, n_maps=n_maps, seed=seed, planners=[p for p in planners.split(",") if p])


COMMANDS = {"evaluate": evaluate, "demo": demo}
BENCH: dict = {}
