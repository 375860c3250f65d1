"""``dare-jax bench train`` and ``bench infer``: samples/s of the full train step, and the
latency of one planning call (encoder for the new frame + DDIM sampling) through jit."""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.core.config import EnvConfig
from dare_jax.core.features import lattice_node_features
from dare_jax.core.model_config import ModelConfig, TrainConfig, preset
from dare_jax.data.reader import CorpusReader
from dare_jax.data.store import CorpusWriter
from dare_jax.data.synthetic import synthetic_episode
from dare_jax.model.graph_batch import FlatGraph, lattice_graph
from dare_jax.model.policy import DarePolicy, count_params
from dare_jax.train.data import pack_batch
from dare_jax.train.loop import corpus_config, new_states
from dare_jax.train.step import make_train_step


def _reader(data: str | None, cfg: EnvConfig, tmp: Path) -> CorpusReader:
    if data:
        cfg, _ = corpus_config([Path(data)])
        return CorpusReader(data, cfg, "all")
    with CorpusWriter(tmp, cfg, {"producer": "bench"}, 16) as w:
        for i in range(16):
            w.add(synthetic_episode(cfg, i, steps=80, seed=i))
    return CorpusReader(tmp, cfg, "all")


@dataclasses.dataclass
class StepInputs:
    """What a timed train step needs: the configs, the raw reader batches, their pack
    capacity and the packed batches on the devices (``(FlatGraph, actions)`` each)."""

    mc: ModelConfig
    tc: TrainConfig
    cfg: EnvConfig
    raw: list
    capacity: int
    batches: list


def step_inputs(config: str, batch: int, n_batches: int, data: str | None = None, seed: int = 0,
                diffusion_batch: int = 1, hop_loss: float = 0.0) -> StepInputs:
    """``n_batches`` batches of ``data`` (synthetic episodes when None) packed at one capacity
    and placed on the devices, with the preset's configs set to the batch and options."""
    from dare_jax.model.graph_batch import capacity_for
    from dare_jax.runs.runtime import batch_sharding
    from dare_jax.train.loop import device_putter

    mc, tc = preset(config)
    mc = dataclasses.replace(mc, hop_loss=hop_loss)
    tc = dataclasses.replace(tc, batch_size=batch, diffusion_batch=diffusion_batch)
    with tempfile.TemporaryDirectory() as tmp:
        reader = _reader(data, EnvConfig(), Path(tmp))
        cfg = reader.cfg
        it = reader.batch_ids(batch, epochs=None, seed=seed)
        raw = [reader.samples(next(it)) for _ in range(n_batches)]
    n_dev = jax.device_count()
    cap = capacity_for(max(int(b["node_mask"].reshape(n_dev, -1).sum(-1).max()) for b in raw), tc.node_bucket, cfg)
    put = device_putter(batch_sharding())
    dev = [(FlatGraph(**jax.tree_util.tree_map(put, p)), put(a))
           for p, a in (pack_batch(b, cfg, n_dev, tc.node_bucket, cap) for b in raw)]
    return StepInputs(mc, tc, cfg, raw, cap, dev)


def bench_train(config: str = "paper", batch: int = 32, steps: int = 5, data: str | None = None,
                seed: int = 0, diffusion_batch: int = 1, hop_loss: float = 0.0) -> dict:
    inp = step_inputs(config, batch, steps + 1, data, seed, diffusion_batch, hop_loss)
    mc, tc, cfg, raw, cap, dev = inp.mc, inp.tc, inp.cfg, inp.raw, inp.capacity, inp.batches
    n_dev = jax.device_count()
    states = new_states(mc, tc, cfg, [seed], [tc.lr])
    fn = make_train_step(mc, tc)
    t = time.perf_counter()
    states, m = fn(states, *dev[0])
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t
    t = time.perf_counter()
    for g, a in dev[1:]:
        states, m = fn(states, g, a)
    jax.block_until_ready(m)
    dt = (time.perf_counter() - t) / steps
    nodes = float(np.mean([b["node_mask"].sum(-1).mean() for b in raw]))
    return {"bench": "train", "config": config, "params": count_params(jax.tree_util.tree_map(lambda x: x[0], states.params)),
            "batch": batch, "diffusion_batch": diffusion_batch, "hop_loss": hop_loss, "devices": n_dev,
            "device_kind": jax.devices()[0].device_kind,
            "mean_nodes_per_graph": round(nodes, 1), "capacity_rows": cap,
            "s_per_step": round(dt, 4), "samples_per_s": round(batch / dt, 2), "first_step_s": round(compile_s, 1),
            "data": data or "synthetic", "authors_samples_per_s": 3.4,
            "speedup_vs_authors": round(batch / dt / 3.4, 2)}


def bench_infer(config: str = "paper", batches: tuple[int, ...] = (1, 256), ddim_steps: int = 10, reps: int = 3,
                seed: int = 0) -> dict:
    """One planning call: the belief feature of the new frame (the previous one is cached)
    and DDIM sampling of 8 hops, for B robots at once (lattice layout, jit, vmap)."""
    from dare_jax.model.diffusion import ddim_sample

    mc, tc = preset(config)
    cfg = EnvConfig()
    ep = synthetic_episode(cfg, 0, steps=80, seed=seed)
    t = 60
    feats = lattice_node_features(ep["valid"][t], ep["utility"][t], ep["guidepost"][t], ep["robot"][t], cfg)
    g1 = lattice_graph(jnp.asarray(feats), jnp.asarray(ep["valid"][t]), jnp.asarray(ep["edges"][t]),
                       jnp.asarray(ep["robot"][t]), cfg)
    model = DarePolicy(mc)
    states = new_states(mc, tc, cfg, [seed], [tc.lr])
    params = jax.tree_util.tree_map(lambda x: x[0], states.ema)

    def call(params, g, prev, key):
        feat = model.apply({"params": params}, g, method=DarePolicy.encode)  # [1, d]
        cond = jnp.stack([prev, feat[0]])[None]

        def eps(x, k):
            return model.apply({"params": params}, x, jnp.full((1,), k), cond, method=DarePolicy.predict_noise)

        return ddim_sample(eps, key, (1, mc.pred_horizon, mc.action_dim), mc.diffusion_steps, ddim_steps), feat[0]

    out = {"bench": "infer", "config": config, "ddim_steps": ddim_steps, "nodes": int(ep["valid"][t].sum()),
           "lattice_slots": cfg.n_nodes, "device_kind": jax.devices()[0].device_kind,
           "authors_s_per_call": {"ddpm_100": 1.16, "ddim_10": 0.22}}
    for b in batches:
        gb = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (b,) + x.shape), g1)
        prev = jnp.zeros((b, mc.d_model))
        keys = jax.random.split(jax.random.key(seed), b)
        fn = jax.jit(jax.vmap(call, in_axes=(None, 0, 0, 0)))
        t0 = time.perf_counter()
        jax.block_until_ready(fn(params, gb, prev, keys))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(reps):
            r = fn(params, gb, prev, keys)
        jax.block_until_ready(r)
        dt = (time.perf_counter() - t0) / reps
        out[f"batch{b}"] = {"s_per_call": round(dt, 4), "ms_per_robot": round(1000 * dt / b, 3),
                            "first_call_s": round(first, 1)}
    return out
