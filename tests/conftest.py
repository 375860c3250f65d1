"""Test setup: the JAX compilation cache, and where the authors' maps are."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from dare_jax.runtime import enable_compilation_cache

enable_compilation_cache(os.environ.get("DARE_JAX_CACHE") or Path(__file__).resolve().parents[1] / ".jax_cache")

DARE_MAPS = Path(__file__).resolve().parents[1].parent / "shared" / "dare_maps" / "train"


@pytest.fixture(scope="session")
def dare_maps_dir() -> Path:
    if not DARE_MAPS.is_dir():
        pytest.skip(f"authors' DARE maps not found at {DARE_MAPS} (needs ../shared beside the repo)")
    return DARE_MAPS
