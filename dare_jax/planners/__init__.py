"""Planner registry: ``get_planner(name)`` -> Planner (see ``base.py`` for the interface)."""

from __future__ import annotations

from dare_jax.errors import DareError
from dare_jax.planners.base import Planner

_BUILDERS = {}


def register(name: str):
    def deco(fn):
        _BUILDERS[name] = fn
        return fn

    return deco


def available() -> list[str]:
    _load()
    return sorted(_BUILDERS)


def _load() -> None:
    # importing the modules registers their planners
    from dare_jax.planners import ariadne, classic, dare, expert, nbvp, tare  # noqa: F401  (they register themselves)


def get_planner(name: str, cfg=None, **options) -> Planner:
    """Build planner ``name`` for env config ``cfg`` (default ``EnvConfig()``)."""
    from dare_jax.config import EnvConfig

    _load()
    if name not in _BUILDERS:
        raise DareError(f"unknown planner {name!r}; available: {', '.join(sorted(_BUILDERS))}")
    return _BUILDERS[name](cfg=cfg or EnvConfig(), **options)
