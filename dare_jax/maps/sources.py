"""Where a batch of maps comes from: a PNG file, a folder of PNGs, or ``generated:N:SEED``."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dare_jax.core.config import EnvConfig
from dare_jax.maps.io import MapError, load_maps, validate_maps

DARE_MAPS_ENV = "DARE_MAPS_DIR"


def dare_maps_dir() -> Path:
    """Where the authors' DARE maps are: ``$DARE_MAPS_DIR`` when set, else
    ``../shared/dare_maps/train`` beside the repository root (a source checkout's layout).

    The one place that knows; the path may not exist (callers say so by name).
    """
    env = os.environ.get(DARE_MAPS_ENV)
    if env:
        return Path(env).expanduser()
    return Path(__file__).resolve().parents[2].parent / "shared" / "dare_maps" / "train"


def shown_maps(spec: str) -> str:
    """A maps spec as tables and model cards print it: ``$DARE_MAPS_DIR`` when it is the
    authors' maps folder (``dare_maps_dir``, by whatever path it was named), else as given,
    so that what is written names no folder of the machine it was made on."""
    if spec.startswith("generated:"):
        return spec
    try:
        return f"${DARE_MAPS_ENV}" if os.path.samefile(spec, dare_maps_dir()) else spec
    except OSError:  # either does not exist (here)
        return spec


def resolve_maps(spec: str, cfg: EnvConfig, limit: int | None = None, skip: int = 0):
    """-> (names list[str], free bool[B, H, W], start int32[B, 2]) as NumPy arrays: the maps
    of ``spec`` after leaving out the first ``skip`` (in file-name order: the first 100 DARE
    train maps are the evaluation stand-ins, the next 100 the tuning maps), at most ``limit``."""
    if skip < 0:
        raise MapError(f"--skip-maps must be >= 0, got {skip}")
    limit = None if limit is None else skip + limit
    if spec.startswith("generated:"):
        parts = spec.split(":")
        if len(parts) != 3 or not parts[1].isdigit() or not parts[2].lstrip("-").isdigit():
            raise MapError(f"{spec}: expected generated:N:SEED (e.g. generated:64:0)")
        n, seed = int(parts[1]), int(parts[2])
        if limit is not None:
            n = min(n, limit)
        if n <= 0:
            raise MapError(f"{spec}: N must be positive")
        import jax

        from dare_jax.maps.generator import generate_maps

        free, start = generate_maps(jax.random.PRNGKey(seed), n, cfg)
        names = [f"gen{seed}_{i}" for i in range(n)]
        free, start = np.asarray(free), np.asarray(start)
    else:
        names, free, start = load_maps(spec, cfg, limit=limit)
    if skip:
        if skip >= len(names):
            raise MapError(f"--skip-maps {skip} leaves none of the {len(names)} maps of {spec}")
        names, free, start = names[skip:], free[skip:], start[skip:]
    validate_maps(free, start, names)
    return names, free, start
