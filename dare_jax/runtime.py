"""Process-level JAX settings: the persistent compilation cache."""

from __future__ import annotations

import os
from pathlib import Path


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turn on JAX's persistent compilation cache (``$DARE_JAX_CACHE`` or ~/.cache/dare-jax/xla)."""
    import jax

    path = Path(path or os.environ.get("DARE_JAX_CACHE") or Path.home() / ".cache" / "dare-jax" / "xla")
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
