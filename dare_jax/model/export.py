"""JAX side of the weight files: export a training run, load weights for the JAX planner."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.core.config import EnvConfig
from dare_jax.core.errors import DareError
from dare_jax.core.model_config import ModelConfig
from dare_jax.core.schedule import cosine_schedule
from dare_jax.core.weights import (
    HEAD_PICKS,
    SamplerError,
    WeightsError,
    flatten,
    is_ariadne_file,
    read_weights,
    sampler_settings,
    unflatten,
    write_weights,
)

# EnvConfig fields the policy's inputs depend on: a mismatch makes the weights meaningless
GRAPH_FIELDS = ("neighbour_radius",)


def checked_sampler(schedule: dict | None = None, votes=None, temperature=None, hot_after=None,
                    pick=None, mc: ModelConfig | None = None) -> tuple[int, float, int, str]:
    """``core.weights.sampler_settings`` with a DareError naming the bad setting; with the
    model config ``mc``, pick "head" (or "head-escape") also needs a model with a hop head."""
    try:
        settings = sampler_settings(schedule, votes, temperature, hot_after, pick)
    except SamplerError as e:
        raise DareError(str(e)) from None
    if mc is not None and settings[3] in HEAD_PICKS and not mc.hop_loss > 0:
        raise DareError(f"pick '{settings[3]}' needs weights with a hop head, and these have none "
                        "(train with --set hop_loss=W, or pick 'majority')")
    return settings


def schedule_record(mc: ModelConfig, votes: int = 1, temperature: float = 1.0, hot_after: int = 0,
                    pick: str = "majority") -> dict:
    """The sampler settings a weight file carries: schedule, DDIM steps, ``votes`` (hop
    sequences sampled per plan), ``temperature`` (the scale of DDIM's initial noise),
    ``hot_after`` (temperature 1 from the N-th visit of a node; 0 never) and ``pick`` (the
    executed hop: the samples' majority, or the hop head's choice among them); the last four
    are the planners' defaults for this file."""
    votes, temperature, hot_after, pick = checked_sampler(None, votes, temperature, hot_after, pick, mc)
    s = cosine_schedule(mc.diffusion_steps)
    return {"kind": "squaredcos_cap_v2", "steps": mc.diffusion_steps, "ddim_steps": mc.ddim_steps,
            "votes": votes, "temperature": temperature, "hot_after": hot_after, "pick": pick,
            "alphas_cumprod": s["alphas_cumprod"].tolist()}


def export_params(params, mc: ModelConfig, cfg: EnvConfig, out, meta: dict | None = None, votes: int = 1,
                  temperature: float = 1.0, hot_after: int = 0, pick: str = "majority") -> Path:
    """Write a weight file. ``coord_scale`` is folded into the embedding (its kernel rows for
    x and y), so the file's model has coord_scale 1 and any reader computes the same function.
    The hop head of a model trained with ``ModelConfig.hop_loss`` is kept (``pick`` "head"
    plans with it)."""
    tree = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), _to_dict(params))
    if mc.coord_scale != 1.0:
        import dataclasses

        k = tree["encoder"]["embed"]["kernel"].copy()
        k[:2] *= np.float32(mc.coord_scale)
        tree["encoder"]["embed"]["kernel"] = k
        mc = dataclasses.replace(mc, coord_scale=1.0)
    return write_weights(out, flatten(tree), mc.to_dict(), cfg.to_dict(), schedule_record(mc, votes, temperature, hot_after, pick), meta)


def _to_dict(tree):
    if hasattr(tree, "items"):
        return {k: _to_dict(v) for k, v in tree.items()}
    return tree


def load_weights(path, cfg: EnvConfig | None = None) -> tuple[ModelConfig, dict, dict]:
    """(ModelConfig, params as jnp arrays, manifest) from an exported ``.npz``.

    A training RUN folder is read one layer up, by ``dare_jax.train.weights.load_weights``
    (it needs the train state's layout); this function names such a folder and stops.
    """
    p = Path(path)
    if p.is_dir():
        raise DareError(f"{p} is a folder, not a weight file: export it with `dare-jax export {p}`")
    try:
        arrays, manifest = read_weights(p)
    except WeightsError as e:
        raise DareError(str(e)) from None
    if is_ariadne_file(manifest):
        raise DareError(f"{p} holds ARiADNE weights, not DARE's (planner 'ariadne' runs them)")
    mc = ModelConfig.from_dict(manifest["model"])
    check_graph(manifest["graph"], cfg, str(p))
    return mc, jax.tree_util.tree_map(jnp.asarray, unflatten(arrays)), manifest


def check_graph(trained: dict, cfg: EnvConfig | None, where: str) -> None:
    if cfg is None:
        return
    have = cfg.to_dict()
    for f in GRAPH_FIELDS:
        if trained.get(f) != have.get(f):
            raise DareError(f"{where}: trained with {f}={trained.get(f)}, the environment has {have.get(f)}")
