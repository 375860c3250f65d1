"""Probe a trained encoder for the expert's next hop with read-outs of other shapes: is the
hop head's open-loop accuracy bounded by its shape (a linear map of the robot's feature) or
by the features?

    python experiments/head_probe.py RUN CORPUS [CORPUS ...] [--train 12800] [--val 1280]
        [--steps 3000] [--weight-decay 1e-4] [--hidden 128] [--seed 0] [--features FILE]

The encoder of RUN's latest EMA weights is frozen. For ``--train`` samples of the corpus's
training split and ``--val`` of its validation split it gives the robot's belief feature
(the feature the hop head reads) and the final encoder layer's features of the robot's 25
neighbour-slot nodes. Three read-outs are then fit on the training samples by
cross-entropy (AdamW, batches of 256, ``--steps`` steps) and scored on the validation
samples, every one over the robot's edges only:

- ``linear``: a dense layer on the robot's feature, the project's hop head refit;
- ``mlp``: one hidden ReLU layer of ``--hidden`` units on the robot's feature;
- ``pointer``: each slot scored from the robot's feature, that slot's node feature and a
  learned slot embedding (one hidden ReLU layer), as a pointer network scores neighbours.

``trained_head`` is the run's own head on the same validation samples, over the edges.
Prints one JSON line. ``--features FILE`` keeps the extracted features in FILE (an .npz)
and reads them back on a rerun with the same settings while RUN's latest checkpoint is the
same, so read-outs can be refit quickly.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dare_jax.core.errors import DareError
from dare_jax.data.reader import CorpusReader
from dare_jax.model.graph_batch import FlatGraph
from dare_jax.model.policy import DarePolicy, decode_hops, hop_radius
from dare_jax.train.data import pack_batch
from dare_jax.runs.checkpoints import manager
from dare_jax.train.loop import corpus_config, read_run_config
from dare_jax.train.weights import load_run_params

PACK = 32  # samples per encoded pack
FIELDS = ("robot", "slots", "edge", "label", "head")


def extract(run: Path, data: list[Path], n_train: int, n_val: int, seed: int) -> dict:
    """{train_*/val_* arrays of FIELDS, "step"}: the frozen encoder's features of the samples."""
    cfg, _ = corpus_config(data)
    mc, params, info = load_run_params(run, cfg, which="latest")
    tc = read_run_config(run)[1]  # the run's validation split, and its pack sizes (few shapes, few compiles)
    if not mc.hop_loss > 0:
        raise DareError(f"{run} was trained without the hop head (hop_loss 0): nothing to compare with")
    model = DarePolicy(mc)
    last = f"layer{mc.enc_layers - 1}"

    @jax.jit
    def one(g, a):
        r, st = model.apply({"params": params}, g, method=DarePolicy.encode, capture_intermediates=True,
                            mutable=["intermediates"])
        h = st["intermediates"]["encoder"][last]["__call__"][0]  # [C, d], every node
        b = a.shape[0]
        robot = g.robot.reshape(b, mc.obs_horizon)[:, -1]  # the current observation's robot row
        feat = r.reshape(b, mc.obs_horizon, -1)[:, -1]
        edge = g.edge[robot]
        slots = h[jnp.clip(g.nbr[robot], 0, h.shape[0] - 1)]
        slots = jnp.where(edge[..., None], slots, 0.0)  # [b, K, d], zero off the edges
        label = decode_hops(a[:, mc.obs_horizon - 1], hop_radius(mc))
        head = model.apply({"params": params}, feat, method=DarePolicy.hop_logits)
        return feat, slots, edge, label, head

    out = {"step": info["step"]}
    for split, n, s in (("train", n_train, seed), ("val", n_val, seed + 1)):
        reader = CorpusReader(data, cfg, split, tc.val_fraction, pad_end=True)
        if len(reader) < n:
            raise DareError(f"the {split} split holds {len(reader)} samples, fewer than --{split} {n}")
        idx = np.random.default_rng(s).choice(len(reader), n, replace=False)
        parts = []
        for i in range(0, n - n % PACK, PACK):
            packs, actions = pack_batch(reader.samples(idx[i:i + PACK]), cfg, 1, tc.node_bucket)
            g = FlatGraph(**jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), packs))
            parts.append([np.asarray(x) for x in one(g, jnp.asarray(actions[0]))])
        for name, x in zip(FIELDS, zip(*parts)):
            out[f"{split}_{name}"] = np.concatenate(x)
    return out


def _init(kind: str, d: int, k: int, hidden: int, key) -> dict:
    ks = jax.random.split(key, 4)

    def dense(key, n_in, n_out):
        return jax.random.normal(key, (n_in, n_out)) / np.sqrt(n_in)

    if kind == "linear":
        return {"w": dense(ks[0], d, k), "b": jnp.zeros(k)}
    if kind == "mlp":
        return {"w1": dense(ks[0], d, hidden), "b1": jnp.zeros(hidden), "w2": dense(ks[1], hidden, k),
                "b2": jnp.zeros(k)}
    return {"wr": dense(ks[0], d, hidden), "wh": dense(ks[1], d, hidden),
            "slot": 0.1 * jax.random.normal(ks[2], (k, hidden)), "b1": jnp.zeros(hidden), "w2": dense(ks[3], hidden, 1)}


def _logits(kind: str, p: dict, robot, slots, edge):
    if kind == "linear":
        z = robot @ p["w"] + p["b"]
    elif kind == "mlp":
        z = jax.nn.relu(robot @ p["w1"] + p["b1"]) @ p["w2"] + p["b2"]
    else:
        u = (robot @ p["wr"])[:, None] + slots @ p["wh"] + p["slot"][None] + p["b1"]
        z = (jax.nn.relu(u) @ p["w2"])[..., 0]
    return jnp.where(edge, z, -1e9)


def fit(kind: str, f: dict, steps: int, weight_decay: float, hidden: int, seed: int) -> tuple[float, float]:
    """(training accuracy, validation accuracy) of one read-out fit on the training features."""
    x = {n: jnp.asarray(f[f"train_{n}"]) for n in FIELDS}
    p = _init(kind, x["robot"].shape[-1], x["slots"].shape[1], hidden, jax.random.key(seed))
    opt = optax.adamw(3e-3, weight_decay=weight_decay)

    @jax.jit
    def step(p, st, key):
        i = jax.random.choice(key, x["label"].shape[0], (256,))

        def loss(p):
            z = _logits(kind, p, x["robot"][i], x["slots"][i], x["edge"][i])
            return optax.softmax_cross_entropy_with_integer_labels(z, x["label"][i]).mean()

        u, st = opt.update(jax.grad(loss)(p), st, p)
        return optax.apply_updates(p, u), st

    st = opt.init(p)
    for key in jax.random.split(jax.random.key(seed + 1), steps):
        p, st = step(p, st, key)

    def acc(split):
        z = _logits(kind, p, *(jnp.asarray(f[f"{split}_{n}"]) for n in ("robot", "slots", "edge")))
        return round(float(np.mean(np.asarray(z).argmax(-1) == f[f"{split}_label"])), 4)

    return acc("train"), acc("val")


def latest_step(run: Path) -> int | None:
    """The step of RUN's latest checkpoint."""
    return manager(run, read_run_config(run)[1].keep_best).latest_step()


def probe(run: Path, data: list[Path], n_train: int = 12800, n_val: int = 1280, steps: int = 3000,
          weight_decay: float = 1e-4, hidden: int = 128, seed: int = 0, features: Path | None = None) -> dict:
    key = {"run": str(run), "data": [str(d) for d in data], "train": n_train, "val": n_val, "seed": seed}
    f = None
    if features is not None and features.is_file():
        with np.load(features) as z:  # kept features serve a rerun of the same settings and checkpoint
            if json.loads(str(z["key"])) == key and int(z["step"]) == latest_step(run):
                f = {k: z[k] for k in z.files if k != "key"}
    if f is None:
        f = extract(run, data, n_train, n_val, seed)
        if features is not None:
            np.savez(features, key=json.dumps(key), **f)
    head = np.where(f["val_edge"], f["val_head"], -np.inf).argmax(-1)
    out = {"run": str(run), "step": int(f["step"]), "train_samples": int(len(f["train_label"])),
           "val_samples": int(len(f["val_label"])), "trained_head": round(float(np.mean(head == f["val_label"])), 4)}
    for kind in ("linear", "mlp", "pointer"):
        out[kind] = dict(zip(("train", "val"), fit(kind, f, steps, weight_decay, hidden, seed)))
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path)
    p.add_argument("data", type=Path, nargs="+")
    p.add_argument("--train", type=int, default=12800)
    p.add_argument("--val", type=int, default=1280)
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--features", type=Path)
    a = p.parse_args(argv)
    for flag, v, least in (("--train", a.train, PACK), ("--val", a.val, PACK), ("--steps", a.steps, 1),
                           ("--hidden", a.hidden, 1)):
        if v < least:
            print(f"head_probe.py: error: {flag} must be >= {least}, got {v}", file=sys.stderr)
            return 1
    if not np.isfinite(a.weight_decay) or a.weight_decay < 0:
        print(f"head_probe.py: error: --weight-decay must be >= 0, got {a.weight_decay}", file=sys.stderr)
        return 1
    try:
        print(json.dumps(probe(a.run, a.data, a.train, a.val, a.steps, a.weight_decay, a.hidden, a.seed, a.features)))
    except DareError as e:
        print(f"head_probe.py: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
