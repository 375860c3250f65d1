"""Variants of the `cpu` train step's heaviest part, timed against the project's own.

    python experiments/train_variants.py layer [--reps 4]
    python experiments/train_variants.py step [--rounds 4] [--steps 5] [--diffusion-batch 4]

``layer``: one encoder neighbour-attention layer, forward and backward, on a packed batch of
64 synthetic samples (4 heads of 16), in the project's block form and in rearrangements of
it: the softmax's division moved past the value product, other block sizes and windows,
a boolean mask, and the gather form. ``step``: whole train steps, the project's and each
variant's compiled in one process and timed in alternation (``--rounds`` rounds of
``--steps`` steps after an untimed one, each round starting one setting later), so that
the machine's drift and the order fall on all of them alike: the division moved, the
unrolled threefry lowering, and 2 or 1 encoder heads (a different model). Prints JSON.
The variants live here only (docs/experiments/train-profile.md); none is part of the
project.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

import dare_jax.model.layers as L
from dare_jax.model.graph_batch import pack
from dare_jax.train.bench import step_inputs
from dare_jax.train.loop import new_states
from dare_jax.train.step import make_train_step


def folded(q, k, v, bias):
    """The block form with the softmax's division after the value product."""
    c, h, dh = q.shape
    nb, _, block, _ = bias.shape
    qb = q.reshape(nb, block, h, dh).transpose(0, 2, 1, 3)
    kw = L._windows(k, block).transpose(0, 2, 3, 1)
    vw = L._windows(v, block).transpose(0, 2, 1, 3)
    s = jnp.matmul(qb, kw) * (1.0 / math.sqrt(dh)) + bias
    e = jnp.exp(s - jax.lax.stop_gradient(s.max(-1, keepdims=True)))
    return (jnp.matmul(e, vw) / e.sum(-1, keepdims=True)).transpose(0, 2, 1, 3).reshape(c, h, dh)


def windowed(nbr: np.ndarray, edge: np.ndarray, block: int, pad: int, boolean: bool = False):
    """Blocks of ``block`` rows over a window of ``pad`` rows either side (division moved)."""
    c = nbr.shape[0]
    pos = nbr - ((np.arange(c) // block) * block - pad)[:, None]
    ok = edge & (nbr < c)
    if pos[ok].min() < 0 or pos[ok].max() >= block + 2 * pad:
        raise ValueError(f"a neighbour lies beyond {pad} rows of its block")
    m = np.zeros((c, block + 2 * pad), bool)
    r, k = np.nonzero(ok)
    m[r, pos[r, k]] = True
    mask = jnp.asarray(m.reshape(c // block, 1, block, block + 2 * pad))
    bias = jnp.where(mask, 0.0, L.NEG).astype(jnp.float32)
    wide = -(-pad // block) * block

    def win(x):
        xp = jnp.pad(x, ((wide, wide),) + ((0, 0),) * (x.ndim - 1))
        parts = [xp[i * block: i * block + c].reshape((c // block, block) + x.shape[1:])
                 for i in range(2 * wide // block + 1)]
        return jnp.concatenate(parts, 1)[:, wide - pad: wide - pad + block + 2 * pad]

    def f(q, k, v):
        h, dh = q.shape[1:]
        qb = q.reshape(c // block, block, h, dh).transpose(0, 2, 1, 3)
        s = jnp.matmul(qb, win(k).transpose(0, 2, 3, 1)) * (1.0 / math.sqrt(dh))
        s = jnp.where(mask, s, L.NEG) if boolean else s + bias
        e = jnp.exp(s - jax.lax.stop_gradient(s.max(-1, keepdims=True)))
        o = jnp.matmul(e, win(v).transpose(0, 2, 1, 3)) / e.sum(-1, keepdims=True)
        return o.transpose(0, 2, 1, 3).reshape(c, h, dh)
    return f


def layer(reps: int = 4) -> dict:
    inp = step_inputs("cpu", 64, 1)
    b, cfg = inp.raw[0], inp.cfg
    p = pack(b["node_features"], b["node_mask"], b["edge_mask"], b["robot"], cfg, bucket=512)
    c = p["feats"].shape[0]
    rng = np.random.default_rng(0)
    q, k, v, w = (jnp.asarray(rng.normal(size=(c, 4, 16)).astype(np.float32)) for _ in range(4))
    nbr, edge = p["nbr"], p["edge"]
    bias = L.band_bias(jnp.asarray(p["band"]))
    variants = {"block form (T 64, window 192)": lambda q, k, v: L.band_attention(q, k, v, bias),
                "division moved": lambda q, k, v: folded(q, k, v, bias)}
    for blk, pad in [(64, 56), (32, 56), (16, 56), (16, 48), (8, 56)]:
        try:
            variants[f"T {blk}, window {blk + 2 * pad}"] = windowed(nbr, edge, blk, pad)
        except ValueError as e:
            variants[f"T {blk}, window {blk + 2 * pad}"] = str(e)
    variants["T 32, window 144, boolean mask"] = windowed(nbr, edge, 32, 56, boolean=True)
    variants["gather form"] = lambda q, k, v: L.gather_attention(q, k, v, jnp.asarray(nbr), jnp.asarray(edge))
    out = {"rows": c, "edges_per_row": round(float(p["edge"][p["valid"]].sum(1).mean()), 2), "ms": {}}
    for name, f in variants.items():
        if isinstance(f, str):
            out["ms"][name] = f
            continue
        g = jax.jit(jax.value_and_grad(lambda q, k, v, f=f: jnp.sum(f(q, k, v) * w), argnums=(0, 1, 2)))
        jax.block_until_ready(g(q, k, v))
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            jax.block_until_ready(g(q, k, v))
            ts.append(time.perf_counter() - t)
        out["ms"][name] = round(min(ts) * 1e3, 1)
        print(name, out["ms"][name], flush=True)
    return out


def step(rounds: int = 4, steps: int = 5, diffusion_batch: int = 4) -> dict:
    from jax._src.interpreters import mlir
    from jax._src.random import threefry2x32 as tf

    inp = step_inputs("cpu", 64, steps + 1, diffusion_batch=diffusion_batch, hop_loss=0.1)
    mc0, tc, cfg, cap, dev = inp.mc, inp.tc, inp.cfg, inp.capacity, inp.batches
    plain, rolled = L.band_attention, tf._threefry2x32_cpu_lowering_rule
    setups = {"project": (mc0, plain, rolled), "division moved": (mc0, folded, rolled),
              "unrolled threefry": (mc0, plain, tf._threefry2x32_lowering_rule),
              "2 encoder heads": (dataclasses.replace(mc0, enc_heads=2), plain, rolled),
              "1 encoder head": (dataclasses.replace(mc0, enc_heads=1), plain, rolled)}
    runs = {}
    for name, (mc, attn, rule) in setups.items():
        L.band_attention = attn  # read when the step is traced, on its first call below
        mlir.register_lowering(tf.threefry2x32_p, rule, platform="cpu")
        fn = make_train_step.__wrapped__(mc, tc)  # a fresh jit, not the cached one
        st, m = fn(new_states(mc, tc, cfg, [0], [tc.lr]), *dev[0])
        jax.block_until_ready(m)
        runs[name] = [fn, st, m, []]
    L.band_attention = plain
    mlir.register_lowering(tf.threefry2x32_p, rolled, platform="cpu")
    names = list(runs)
    for i in range(rounds):
        for name in names[i % len(names):] + names[:i % len(names)]:  # each round starts with the next
            r = runs[name]
            fn, st, m = r[:3]
            st, m = fn(st, *dev[1])  # untimed: the first call after another program's is slower
            jax.block_until_ready(m)
            t = time.perf_counter()
            for g, a in dev[1:]:
                st, m = fn(st, g, a)
            jax.block_until_ready(m)
            r[1], r[2] = st, m
            r[3].append(round((time.perf_counter() - t) / steps, 3))
        print({k: r[3][-1] for k, r in runs.items()}, flush=True)
    base = runs["project"]
    return {"diffusion_batch": diffusion_batch, "rows": cap,
            "s_per_step": {k: r[3] for k, r in runs.items()},
            "speedup_per_round": {k: [round(a / b, 3) for a, b in zip(base[3], r[3])] for k, r in runs.items()
                                  if k != "project"},
            "last_loss": {k: float(np.asarray(r[2]["loss"]).ravel()[0]) for k, r in runs.items()},
            "same_params_as_project": {k: bool(jax.tree_util.tree_all(jax.tree_util.tree_map(
                lambda a, b: bool(np.array_equal(np.asarray(a), np.asarray(b))), base[1].params, r[1].params)))
                for k, r in runs.items() if k != "project" and "head" not in k}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=["layer", "step"])
    ap.add_argument("--reps", type=int, default=4, help="layer: timed calls (the fastest is kept)")
    ap.add_argument("--rounds", type=int, default=4, help="step: rounds of alternation")
    ap.add_argument("--steps", type=int, default=5, help="step: steps a round")
    ap.add_argument("--diffusion-batch", type=int, default=4, help="step: noise draws per encoded sample")
    a = ap.parse_args(argv)
    if min(a.reps, a.rounds, a.steps, a.diffusion_batch) < 1:
        ap.error("--reps, --rounds, --steps and --diffusion-batch must be at least 1")
    res = layer(a.reps) if a.what == "layer" else step(a.rounds, a.steps, a.diffusion_batch)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
