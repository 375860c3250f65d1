"""The DARE policy module: encoder + noise model, and the training loss.

Params are one pytree ``{"encoder": ..., "noise": ...}``; ``encode`` maps a FlatGraph to
belief features [G, d], ``predict_noise`` runs the noise model.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.core.actions import decode_actions
from dare_jax.core.errors import DareError
from dare_jax.core.model_config import ModelConfig, student_layers
from dare_jax.core.schedule import cosine_schedule
from dare_jax.model.encoder import GraphEncoder
from dare_jax.model.graph_batch import FlatGraph
from dare_jax.model.noise import NoiseModel


class DarePolicy(nn.Module):
    cfg: ModelConfig
    dtype: Any = jnp.float32  # the encoder's matmul compute type (training may use bfloat16)

    def setup(self):
        self.encoder = GraphEncoder(self.cfg, dtype=self.dtype)
        self.noise = NoiseModel(self.cfg)
        if self.cfg.hop_loss > 0:  # the read-out ModelConfig.hop_loss trains (planning with pick "head")
            self.hop = nn.Dense(hop_slots(self.cfg))

    def encode(self, g: FlatGraph):
        return self.encoder(g).astype(jnp.float32)

    def predict_noise(self, x, k, cond, train: bool = False):
        return self.noise(x, k, cond, train)

    def hop_logits(self, feats):
        """Logits [..., (2r + 1)^2] of the robot's neighbour slots from belief features [..., d]."""
        return self.hop(feats)

    def __call__(self, g: FlatGraph, x, k, train: bool = False):
        feats = self.encode(g)
        cond = feats.reshape(-1, self.cfg.obs_horizon, feats.shape[-1])
        if self.cfg.hop_loss > 0:  # touched so that ``init`` creates the head
            self.hop_logits(cond[:, -1])
        return self.predict_noise(x, k, cond, train)


def hop_radius(cfg: ModelConfig) -> int:
    """The neighbour radius r of a model whose actions are 2 (2r + 1) values."""
    return (cfg.action_dim // 2 - 1) // 2


def hop_slots(cfg: ModelConfig) -> int:
    """The robot's neighbour slots, (2r + 1)^2."""
    return (2 * hop_radius(cfg) + 1) ** 2


def decode_hops(x: jax.Array, r: int) -> jax.Array:
    """Action vectors [..., 2(2r+1)] -> neighbour index k int32, under jit: the codec of
    ``dare_jax.core.actions`` (``decode_actions``) on JAX arrays."""
    return decode_actions(x, r)


def init_params(cfg: ModelConfig, key: jax.Array, g: FlatGraph) -> dict:
    """Parameters from a sample FlatGraph whose graph count is a multiple of To: ``init``'s
    values bit for bit (the same initialisers, op by op), without running the forward pass
    or tracing the model again for another key (``_init_program``)."""
    leaves, tree = jax.tree_util.tree_flatten(g)
    run, out_tree = _init_program(cfg, tree, tuple((x.shape, np.dtype(x.dtype)) for x in leaves))
    return jax.tree_util.tree_unflatten(out_tree, run(key))


@functools.lru_cache(maxsize=64)
def _init_program(cfg: ModelConfig, tree, shapes: tuple):
    """The initialisers of ``cfg``'s parameters for a graph of these shapes as a program of
    the key (flax's ``lazy_init`` traced once: the forward pass is traced, never computed),
    run op by op (``jaxpr_as_fun``) as an eager ``init`` would. Returns (run, output tree)."""
    from jax.extend.core import jaxpr_as_fun

    g = jax.tree_util.tree_unflatten(tree, [jax.ShapeDtypeStruct(s, d) for s, d in shapes])
    b = g.n_graphs // cfg.obs_horizon
    x = jax.ShapeDtypeStruct((b, cfg.pred_horizon, cfg.action_dim), jnp.float32)
    k = jax.ShapeDtypeStruct((b,), jnp.int32)
    closed, out = jax.make_jaxpr(lambda key: DarePolicy(cfg).lazy_init({"params": key}, g, x, k)["params"],
                                 return_shape=True)(jax.random.key(0))
    return jaxpr_as_fun(closed), jax.tree_util.tree_structure(out)


def fresh_params(cfg: ModelConfig, env_cfg, seed: int = 0) -> dict:
    """Initial parameters for an env config, from a stand-in graph pair (3 nodes, self edges)."""
    from dare_jax.model.graph_batch import as_flat_graph, pack

    n, to = env_cfg.n_nodes, cfg.obs_horizon
    mask = np.zeros((to, n), bool)
    mask[:, :3] = True
    edges = np.zeros((to, n, env_cfg.n_neighbours), bool)
    edges[..., env_cfg.n_neighbours // 2] = True
    g = as_flat_graph(pack(np.zeros((to, n, cfg.node_dim), np.float32), mask, edges, np.zeros(to, np.int64), env_cfg))
    return init_params(cfg, jax.random.key(seed), g)


# the residual-branch outputs of each layer: zero, and the layer is the identity
_RESIDUAL_OUT = {"encoder": ("attn/out", "ffn/fc2"), "noise": ("self_attn/out", "cross_attn/out", "fc2")}
_GROWABLE = {"encoder": "enc_layers", "noise": "noise_layers"}


def grow_params(params: dict, fresh: dict, have: ModelConfig, want: ModelConfig) -> dict:
    """``params`` of config ``have`` as a model of config ``want``, which may only have more
    encoder and/or noise-model layers. The new layers are appended after the last trained
    one with ``fresh``'s weights and their residual outputs zeroed, so each starts as the
    identity and the grown model computes exactly what ``params`` did (tested). ``want``
    may also differ in ``hop_loss``: a missing hop head starts from ``fresh``'s."""
    diff = {k for k, v in have.to_dict().items() if want.to_dict()[k] != v} - {"hop_loss"}
    # the training-only hop head (ModelConfig.hop_loss) is kept, dropped, or added fresh
    params = {k: v for k, v in params.items() if k != "hop" or want.hop_loss > 0}
    if diff - set(_GROWABLE.values()) or any(getattr(want, f) < getattr(have, f) for f in _GROWABLE.values()):
        raise DareError("can only grow a model by adding encoder / noise-model layers, not by "
                        + ", ".join(f"{k}: {getattr(have, k)} -> {getattr(want, k)}" for k in sorted(diff)))
    flat_p = dict(jax.tree_util.tree_flatten_with_path(params)[0])
    flat_f = jax.tree_util.tree_flatten_with_path(fresh)[0]
    extra = set(flat_p) - {path for path, _ in flat_f}
    if extra:
        raise DareError(f"can not grow: the weights have {len(extra)} parameters the model lacks, e.g. "
                        + "/".join(getattr(k, "key", str(k)) for k in sorted(extra, key=str)[0]))
    out = []
    for path, ref in flat_f:
        keys = [getattr(k, "key", str(k)) for k in path]
        if path in flat_p:
            if np.shape(flat_p[path]) != np.shape(ref):
                raise DareError(f"can not grow: {'/'.join(keys)} has shape {np.shape(flat_p[path])}, "
                                f"the model wants {np.shape(ref)}")
            leaf = jnp.asarray(flat_p[path], ref.dtype)
        else:
            if keys[0] == "hop":
                out.append(ref)
                continue
            sub = "/".join(keys[2:-1])
            if keys[0] not in _GROWABLE or not keys[1].startswith("layer") or not (
                    int(keys[1][5:]) >= getattr(have, _GROWABLE[keys[0]])):
                raise DareError(f"can not grow: {'/'.join(keys)} is missing from the weights")
            leaf = jnp.zeros_like(ref) if sub in _RESIDUAL_OUT[keys[0]] else ref
        out.append(leaf)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(fresh), out)


def thin_params(params: dict, have: ModelConfig, want: ModelConfig) -> dict:
    """``params`` of config ``have`` as a model of config ``want``, which may only have fewer
    noise-model and/or encoder layers: the student's layer i of each is the teacher's layer
    ``student_layers(...)[i]``; everything else (embeddings, the encoder's robot
    cross-attention, the condition MLP, the head) is the teacher's."""
    thinned = {"noise_layers": ("noise", "noise-model"), "enc_layers": ("encoder", "encoder")}
    diff = {k for k, v in have.to_dict().items() if want.to_dict()[k] != v}
    if diff - set(thinned):
        raise DareError("a thinned model differs from its teacher only in noise_layers and enc_layers, not in "
                        + ", ".join(f"{k}: {getattr(have, k)} -> {getattr(want, k)}" for k in sorted(diff - set(thinned))))
    out = dict(params)
    for field, (part, what) in thinned.items():
        keep = student_layers(getattr(have, field), getattr(want, field), what)
        sub = {k: v for k, v in params[part].items() if not k.startswith("layer")}
        sub.update({f"layer{i}": params[part][f"layer{j}"] for i, j in enumerate(keep)})
        out[part] = sub
    return out


def count_params(params) -> int:
    return int(sum(np.prod(p.shape) for p in jax.tree_util.tree_leaves(params)))


def diffusion_loss(cfg: ModelConfig, params, g: FlatGraph, actions: jax.Array, key: jax.Array,
                   train: bool = True) -> jax.Array:
    """MSE over all action tokens of the epsilon (the paper) or x0 prediction: actions float[B, Tp, A] in [-1, 1]."""
    sched = cosine_schedule(cfg.diffusion_steps)
    ac = jnp.asarray(sched["alphas_cumprod"])
    b = actions.shape[0]
    k_t, k_n, k_d = jax.random.split(key, 3)
    k = jax.random.randint(k_t, (b,), 0, cfg.diffusion_steps)
    eps = jax.random.normal(k_n, actions.shape, actions.dtype)
    a = ac[k][:, None, None]
    x = jnp.sqrt(a) * actions + jnp.sqrt(1 - a) * eps
    pred = DarePolicy(cfg).apply({"params": params}, g, x, k, train, rngs={"dropout": k_d})
    return jnp.mean((pred - (actions if cfg.prediction == "sample" else eps)) ** 2)
