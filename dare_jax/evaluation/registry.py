"""Every planner by name: the weight-free ones of ``dare_jax.planners`` and the learned
ones, DARE (``dare_jax.model.planner``) and ARiADNE (``dare_jax.rl.planner``).

``weights`` for ``dare`` is an exported ``.npz`` or a training RUN folder (read through
``dare_jax.train.weights``); for ``ariadne`` a ``train-rl`` RUN folder or an ``export-rl`` file.
Without ``weights`` each runs its shipped file (``dare_jax.core.shipped``).
"""

from __future__ import annotations

from dare_jax.core.config import EnvConfig
from dare_jax.core.errors import DareError
from dare_jax.core.shipped import shipped_weights
from dare_jax.planners import available as _weight_free
from dare_jax.planners import get_planner as _weight_free_planner
from dare_jax.planners.base import Planner

LEARNED = ("ariadne", "dare")


def available() -> list[str]:
    """The names ``get_planner`` builds."""
    return sorted([*_weight_free(), *LEARNED])


def planner_weights(name: str, weights=None):
    """The weights a learned planner loads: ``weights`` when given, else its shipped file."""
    return weights or shipped_weights(name)


def _dare(cfg: EnvConfig, weights=None, sampler="ddim", steps=None, votes=None, temperature=None,
          hot_after=None, pick=None, **_) -> Planner:
    weights = planner_weights("dare", weights)
    from dare_jax.model.planner import load_dare
    from dare_jax.train.weights import load_weights

    return load_dare(weights, cfg, sampler, steps, votes, temperature, hot_after, load=load_weights, pick=pick)


def _ariadne(cfg: EnvConfig, weights=None, **_) -> Planner:
    weights = planner_weights("ariadne", weights)
    from dare_jax.rl.planner import load_ariadne

    return load_ariadne(weights, cfg)


def get_planner(name: str, cfg: EnvConfig | None = None, **options) -> Planner:
    """Build planner ``name`` (see ``available()``) for env config ``cfg`` (default ``EnvConfig()``)."""
    cfg = cfg or EnvConfig()
    if name == "dare":
        return _dare(cfg, **options)
    if name == "ariadne":
        return _ariadne(cfg, **options)
    if name not in _weight_free():
        raise DareError(f"unknown planner {name!r}; available: {', '.join(available())}")
    return _weight_free_planner(name, cfg, **options)
