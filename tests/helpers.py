"""Small shared fixtures for the fast tests: a 40 m world and generated maps for it."""

from __future__ import annotations

import functools
import importlib.util
import os
from pathlib import Path

import jax
import numpy as np

from dare_jax.core.config import EnvConfig

# 100 x 100 cells (40 m, 8 x 8 blocks of 5 m): real rooms and corridors, cheap to run
TINY = EnvConfig(map_h=100, map_w=100, max_steps=96, max_frontiers=96)
# tests/run_suite.py gives its pytest processes one scratch folder for the whole run, where
# fixtures that every file regenerates are kept (the maps below: a compile of the generator
# for each map count, ~15 s, paid once per run instead of once per file)
SHARED = os.environ.get("DARE_JAX_TEST_SHARED")
EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def experiment(name: str):
    """The script ``experiments/<name>.py`` as a module (the scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(name, EXPERIMENTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@functools.lru_cache(maxsize=None)
def tiny_maps(n: int = 4, seed: int = 0):
    """``generate_maps(PRNGKey(seed), n, TINY)`` as NumPy (free, start)."""
    path = Path(SHARED) / f"tiny_maps_{n}_{seed}.npz" if SHARED else None
    if path is not None and path.is_file():
        with np.load(path) as z:
            return z["free"], z["start"]
    from dare_jax.maps.generator import generate_maps

    free, start = generate_maps(jax.random.PRNGKey(seed), n, TINY)
    free, start = np.asarray(free), np.asarray(start)
    if path is not None:
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, free=free, start=start)
        os.replace(tmp, path)  # whole or not at all: another process may read it next
    return free, start
