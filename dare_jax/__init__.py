"""dare-jax: DARE (Diffusion Policy for Autonomous Robot Exploration) as an end-to-end JAX pipeline.

The public API, imported lazily (``import dare_jax`` loads no JAX, so the NumPy-only
onboard planner stays light)::

    import dare_jax as dj

    cfg = dj.EnvConfig()
    names, free, start = dj.resolve_maps("generated:4:0", cfg)
    results, _ = dj.run_planner(dj.get_planner("nearest", cfg), free, start, cfg, seed=0, batch=4)

Layers, lowest first: ``core`` (NumPy-only base) -> ``maps`` / ``belief`` -> ``graph`` ->
``env`` -> ``planners`` -> ``model`` -> ``data`` -> ``runs`` -> ``train`` / ``rl`` ->
``evaluation`` -> ``cli``; ``onboard`` stands on ``core`` alone (docs/architecture.md).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_API = {
    "EnvConfig": "dare_jax.core.config",
    "DareError": "dare_jax.core.errors",
    "ModelConfig": "dare_jax.core.model_config",
    "shipped_weights": "dare_jax.core.shipped",
    "generate_maps": "dare_jax.maps.generator",
    "load_map": "dare_jax.maps.io",
    "load_maps": "dare_jax.maps.io",
    "resolve_maps": "dare_jax.maps.sources",
    "EnvState": "dare_jax.env.env",
    "reset": "dare_jax.env.env",
    "step": "dare_jax.env.env",
    "Planner": "dare_jax.planners.base",
    "rollout": "dare_jax.planners.rollout",
    "load_dare": "dare_jax.model.planner",
    "get_planner": "dare_jax.evaluation.registry",
    "available_planners": "dare_jax.evaluation.registry",
    "run_planner": "dare_jax.evaluation.harness",
    "evaluate": "dare_jax.evaluation.harness",
    "OnboardPlanner": "dare_jax.onboard.planner",
}
_RENAMED = {"available_planners": "available"}

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name in _API:
        value = getattr(importlib.import_module(_API[name]), _RENAMED.get(name, name))
        globals()[name] = value
        return value
    raise AttributeError(f"module 'dare_jax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
