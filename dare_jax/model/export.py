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
    SamplerError,
    WeightsError,
    flatten,
    read_weights,
    sampler_settings,
    unflatten,
    write_weights,
)
from dare_jax.model.policy import without_hop_head

# EnvConfig fields the policy's inputs depend on: a mismatch makes the weights meaningless
GRAPH_FIELDS = ("neighbour_radius",)


def checked_sampler(schedule: dict | None = None, votes=None, temperature=None, hot_after=None) -> tuple[int, float, int]:
    """``core.weights.sampler_settings`` with a DareError naming the bad setting."""
    try:
        return sampler_settings(schedule, votes, temperature, hot_after)
    except SamplerError as e:
        raise DareError(str(e)) from None


def schedule_record(mc: ModelConfig, votes: int = 1, temperature: float = 1.0, hot_after: int = 0) -> dict:
    """The sampler settings a weight file carries: schedule, DDIM steps, ``votes`` (hop
    sequences sampled per plan, majority executed), ``temperature`` (the scale of DDIM's
    initial noise) and ``hot_after`` (temperature 1 from the N-th visit of a node; 0 never);
    the last three are the planners' defaults for this file."""
    votes, temperature, hot_after = checked_sampler(None, votes, temperature, hot_after)
    s = cosine_schedule(mc.diffusion_steps)
    return {"kind": "squaredcos_cap_v2", "steps": mc.diffusion_steps, "ddim_steps": mc.ddim_steps,
            "votes": votes, "temperature": temperature, "hot_after": hot_after,
            "alphas_cumprod": s["alphas_cumprod"].tolist()}


def export_params(params, mc: ModelConfig, cfg: EnvConfig, out, meta: dict | None = None, votes: int = 1,
                  temperature: float = 1.0, hot_after: int = 0) -> Path:
    """Write a weight file. ``coord_scale`` is folded into the embedding (its kernel rows for
    x and y), so the file's model has coord_scale 1 and any reader computes the same function.
    The training-only hop head (``ModelConfig.hop_loss``) is left out."""
    params, mc = without_hop_head(dict(params), mc)
    tree = jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), _to_dict(params))
    if mc.coord_scale != 1.0:
        import dataclasses

        k = tree["encoder"]["embed"]["kernel"].copy()
        k[:2] *= np.float32(mc.coord_scale)
        tree["encoder"]["embed"]["kernel"] = k
        mc = dataclasses.replace(mc, coord_scale=1.0)
    return write_weights(out, flatten(tree), mc.to_dict(), cfg.to_dict(), schedule_record(mc, votes, temperature, hot_after), meta)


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
    if isinstance(manifest.get("model"), dict) and manifest["model"].get("kind") == "ariadne":
        raise DareError(f"{p} holds ARiADNE weights, not DARE's: use planner 'ariadne'")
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
