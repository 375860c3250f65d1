"""Where a training step's time goes: XLA's operations of the jitted train step, by time.

    python experiments/profile_train.py [--config cpu] [--batch 64] [--data CORPUS] [--top 30]

Builds the step as ``dare-jax bench train`` does (synthetic episodes unless ``--data``),
runs it ``--steps`` times under ``jax.profiler.trace`` and prints JSON: the seconds a step
takes untraced, the traced operations summed by part of the model (encoder attention,
encoder FFN, the rest of the encoder, the noise model, the optimiser; forward and
backward apart) and the ``--top`` operations with their shapes and the JAX operation
each came from. Operations run on several threads at once, so the traced milliseconds of
a step may exceed its wall time.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import re
import tempfile
import time

import jax

from dare_jax.train.bench import step_inputs
from dare_jax.train.loop import new_states
from dare_jax.train.step import make_train_step


def part_of(op_name: str) -> str:
    """The model part a JAX ``op_name`` belongs to, with ``/bwd`` for the gradient pass."""
    if "encoder" in op_name:
        sub = "encoder attention" if "/attn/" in op_name else "encoder ffn" if "/ffn/" in op_name else "encoder other"
    elif "noise" in op_name:
        sub = "noise model"
    elif not op_name:
        sub = "unnamed"
    elif any(s in op_name for s in ("adam", "optax", "clip", "ema", "tree")):
        sub = "optimiser"
    else:
        sub = "other"
    return sub + (" / bwd" if "transpose(" in op_name else " / fwd")


def profile(config: str = "cpu", batch: int = 64, steps: int = 3, data: str | None = None, seed: int = 0,
            hop_loss: float = 0.1, diffusion_batch: int = 4, top: int = 30) -> dict:
    inp = step_inputs(config, batch, steps + 1, data, seed, diffusion_batch, hop_loss)
    mc, tc, cfg, cap, dev = inp.mc, inp.tc, inp.cfg, inp.capacity, inp.batches
    states = new_states(mc, tc, cfg, [seed], [tc.lr])
    fn = make_train_step(mc, tc)
    states, m = fn(states, *dev[0])
    jax.block_until_ready(m)
    t = time.perf_counter()
    for g, a in dev[1:]:
        states, m = fn(states, g, a)
    jax.block_until_ready(m)
    wall = (time.perf_counter() - t) / steps
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for g, a in dev[1:]:
                states, m = fn(states, g, a)
            jax.block_until_ready(m)
        (path,) = glob.glob(f"{d}/**/perfetto_trace.json.gz", recursive=True)
        events = json.load(gzip.open(path))
    events = events["traceEvents"] if isinstance(events, dict) else events
    total, calls = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(("$", "ThunkExecutor", "PjitFunction")):
            total[e["name"]] += e.get("dur", 0)
            calls[e["name"]] += 1
    hlo = fn.lower(states, *dev[1]).compile().as_text()

    def describe(name):
        line = re.search(r"\n\s*%?" + re.escape(name) + r" = (\S+)[^\n]*", hlo)
        op = re.search(r'op_name="([^"]*)"', line.group(0)) if line else None
        return (line.group(1) if line else None), (op.group(1) if op else "")

    parts = collections.Counter()
    rows = []
    for name, us in total.most_common():
        shape, op = describe(name)
        parts[part_of(op)] += us
        if len(rows) < top:
            rows.append({"op": name, "ms": round(us / 1e3 / steps, 1), "shape": shape, "from": op.split("/", 1)[-1]})
    traced = sum(total.values()) / 1e3 / steps
    return {"config": config, "batch": batch, "diffusion_batch": diffusion_batch, "hop_loss": hop_loss,
            "capacity_rows": cap, "s_per_step": round(wall, 3),
            "samples_per_s": round(batch / wall, 1), "traced_ms_per_step": round(traced, 1),
            "parts_ms": {k: round(v / 1e3 / steps, 1) for k, v in parts.most_common()},
            "parts_share": {k: round(v / 1e3 / steps / traced, 3) for k, v in parts.most_common()},
            "ops": rows}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=3, help="traced steps (after one to compile)")
    ap.add_argument("--data", default=None, help="a corpus folder (default: synthetic episodes)")
    ap.add_argument("--hop-loss", type=float, default=0.1, help="the hop head's loss weight (the recipe's 0.1)")
    ap.add_argument("--diffusion-batch", type=int, default=4, help="noise draws per encoded sample (the recipe's 4)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--top", type=int, default=30)
    a = ap.parse_args(argv)
    if min(a.batch, a.steps, a.diffusion_batch) < 1 or a.top < 0:
        ap.error("--batch, --steps and --diffusion-batch must be at least 1, --top at least 0")
    print(json.dumps(profile(a.config, a.batch, a.steps, a.data, a.seed, a.hop_loss, a.diffusion_batch, a.top),
                     indent=1))


if __name__ == "__main__":
    main()
