"""Open-loop agreement with the expert of a run trained with the hop head (``hop_loss``):
how often the diffusion's DDIM-sampled current hop is the expert's, and how often the hop
head's most likely hop is, on the same held-out samples of the corpus.

    python experiments/head_accuracy.py RUN CORPUS [CORPUS ...] [--n 384] [--seed 0] [--which latest]

Prints one JSON line. The samples are ``n`` drawn (by ``seed``) from the corpus's validation
split (the run's own split when CORPUS is its corpus); the EMA weights of the checkpoint
``--which`` (best or latest).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.core.errors import DareError
from dare_jax.data.reader import CorpusReader
from dare_jax.model.graph_batch import FlatGraph
from dare_jax.train.data import pack_batch
from dare_jax.train.loop import corpus_config, read_run_config
from dare_jax.train.step import validation_accuracies
from dare_jax.train.weights import load_run_params


def accuracies(run: Path, data: list[Path], n: int = 384, seed: int = 0, which: str = "latest") -> dict:
    cfg, _ = corpus_config(data)
    mc, params, info = load_run_params(run, cfg, which=which)
    if not mc.hop_loss > 0:
        raise DareError(f"{run} was trained without the hop head (hop_loss 0): nothing to compare")
    reader = CorpusReader(data, cfg, "val", read_run_config(run)[1].val_fraction, pad_end=True)
    if len(reader) < n:
        raise DareError(f"the validation split holds {len(reader)} samples, fewer than --n {n}")
    b = reader.samples(np.random.default_rng(seed).choice(len(reader), n, replace=False))
    packs, actions = pack_batch(b, cfg, 1, 32)
    g = FlatGraph(**jax.tree_util.tree_map(jnp.asarray, packs))
    hop, head = validation_accuracies(mc, params, g, jnp.asarray(actions), jax.random.key(seed))  # one encoding
    return {"run": str(run), "step": info["step"], "samples": n,
            "diffusion_hop_accuracy": round(float(hop), 4), "head_hop_accuracy": round(float(head), 4)}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path)
    p.add_argument("data", type=Path, nargs="+")
    p.add_argument("--n", type=int, default=384)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--which", choices=("best", "latest"), default="latest")
    args = p.parse_args(argv)
    if args.n < 1:
        print("head_accuracy.py: error: --n must be >= 1", file=sys.stderr)
        return 1
    try:
        print(json.dumps(accuracies(args.run, args.data, args.n, args.seed, args.which)))
    except DareError as e:
        print(f"head_accuracy.py: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
