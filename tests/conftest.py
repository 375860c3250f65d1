"""Test setup: the JAX compilation cache (off), and where the authors' maps are."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import pytest

from dare_jax.runs.runtime import enable_compilation_cache

# The persistent compilation cache: DARE_JAX_TEST_CACHE=DIR, which tests/run_suite.py sets to a
# folder of its run (empty at the start), so the per-file processes read back what the files
# before them compiled; a plain `pytest` runs without it. The CLI commands and subprocesses the
# tests start inherit the variable. (The single-process suite once segfaulted inside XLA,
# jax 0.10.2 on CPU, with and without the cache: hence one process per file.)
if os.environ.get("DARE_JAX_TEST_CACHE"):
    os.environ["DARE_JAX_CACHE"] = os.environ["DARE_JAX_TEST_CACHE"]
    enable_compilation_cache(Path(os.environ["DARE_JAX_TEST_CACHE"]))
    # every compile, the many small ones of eager code too: each file repeats most of them
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
else:
    os.environ["DARE_JAX_CACHE"] = "off"
    enable_compilation_cache()

@pytest.fixture(scope="session")
def dare_maps_dir() -> Path:
    """The authors' DARE maps (``dare_jax.maps.sources.dare_maps_dir``); the tests that need
    them skip, saying how to enable them, when the folder is absent."""
    from dare_jax.maps.sources import DARE_MAPS_ENV, dare_maps_dir as where

    maps = where()
    if not maps.is_dir():
        pytest.skip(f"authors' DARE maps not found at {maps}: set {DARE_MAPS_ENV} to their folder, "
                    f"or put them at ../shared/dare_maps/train beside the repository")
    return maps


@pytest.fixture(scope="session")
def tiny_corpus(tmp_path_factory) -> Path:
    """A small corpus of synthetic episodes on the TINY world (24 episodes, 30 steps each)."""
    from dare_jax.data.store import CorpusWriter
    from dare_jax.data.synthetic import synthetic_episode
    from tests.helpers import TINY

    out = tmp_path_factory.mktemp("corpus") / "tiny"
    with CorpusWriter(out, TINY, {"producer": "tests", "maps": "generated:4:0"}, 8) as w:
        for i in range(24):
            w.add(synthetic_episode(TINY, i, steps=30, seed=i))
    return out
