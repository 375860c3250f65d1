"""``dare-jax train``: the training loop around the jitted step.

RUN folder::

    config.json        preset, model / train / env configs, data, seed, peak lr
    metrics.jsonl      one JSON object per log, validation and closed-loop record
    tb/                TensorBoard event files (the same scalars)
    checkpoints/       orbax: latest + best k by validation loss (``checkpoints``)
    loss.png           loss curves, written at the end

Exactness: batch i, the step's noise and dropout are pure functions of (seed, i), and the
state is saved whole, so a run stopped at step n and resumed reaches the same step-2n
state as one that never stopped (tested).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from dare_jax.core.config import EnvConfig
from dare_jax.core.errors import DareError
from dare_jax.core.model_config import THIN_ENCODER_FEATURES, ModelConfig, TrainConfig, preset
from dare_jax.data.manifest import as_paths, load_many, part_metas
from dare_jax.data.reader import CorpusReader, is_val_episode
from dare_jax.model.graph_batch import FlatGraph
from dare_jax.model.policy import count_params, init_params, thin_params
from dare_jax.runs import checkpoints as ckpt
from dare_jax.runs.runlog import RunLog
from dare_jax.runs.runtime import is_primary, place_state, process_local
from dare_jax.train.data import Prefetcher, fixed_batches, pack_batch
from dare_jax.train.step import (
    TrainState,
    init_state,
    make_eval_hops,
    make_eval_loss,
    make_train_step,
)

CONFIG_FILE = "config.json"


# ---- configs and run folders ------------------------------------------------------------------

def corpus_config(data: list[Path]) -> tuple[EnvConfig, list[dict]]:
    manifests, cfg = load_many(as_paths(data), None)
    return cfg, manifests


def read_run_config(run: Path) -> tuple[ModelConfig, TrainConfig, EnvConfig, dict]:
    f = Path(run) / CONFIG_FILE
    if not f.is_file():
        raise DareError(f"{run} is not a training run folder (no {CONFIG_FILE})")
    try:
        d = json.loads(f.read_text())
        return (ModelConfig.from_dict(d["model"]), TrainConfig.from_dict(d["train"]), EnvConfig(**d["env"]), d)
    except (KeyError, TypeError, ValueError) as e:
        raise DareError(f"{f} is not a valid run config ({e})") from None


def _sample_graph(mc: ModelConfig, cfg: EnvConfig, bucket: int) -> FlatGraph:
    """A stand-in packed batch (one sample) with the shapes parameters need."""
    n = cfg.n_nodes
    mask = np.zeros((1, mc.obs_horizon, n), bool)
    mask[..., 0] = True
    edges = np.zeros((1, mc.obs_horizon, n, cfg.n_neighbours), bool)
    feats = np.zeros((1, mc.obs_horizon, n, mc.node_dim), np.float32)
    b = {"node_features": feats, "node_mask": mask, "edge_mask": edges, "robot": np.zeros((1, mc.obs_horizon), np.int32),
         "actions": np.zeros((1, mc.pred_horizon, mc.action_dim), np.float32)}
    packs, _ = pack_batch(b, cfg, 1, bucket)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), FlatGraph(**packs))


@functools.lru_cache(maxsize=None)
def abstract_state_for(mc: ModelConfig, tc: TrainConfig, cfg: EnvConfig):
    def make():
        g = _sample_graph(mc, cfg, 32)
        return init_state(init_params(mc, jax.random.key(0), g), tc, jax.random.key(0))

    return jax.eval_shape(make)


def new_states(mc: ModelConfig, tc: TrainConfig, cfg: EnvConfig, seeds: list[int], lrs: list[float]) -> TrainState:
    """Fresh states for R runs, stacked on a leading run axis."""
    g = _sample_graph(mc, cfg, 32)
    states = []
    for s, lr in zip(seeds, lrs):
        k_init, k_run = jax.random.split(jax.random.key(s))
        states.append(init_state(init_params(mc, k_init, g), tc, k_run, lr))
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)


def with_params(states: TrainState, params, what: str) -> TrainState:
    """``states`` with params and EMA replaced by ``params`` (every run; the same tree)."""
    if jax.tree_util.tree_structure(params) != jax.tree_util.tree_structure(run_index(states, 0).params):
        raise DareError(f"{what}: its parameter tree does not match this model's")
    stacked = jax.tree_util.tree_map(lambda x, ref: jnp.broadcast_to(jnp.asarray(x, ref.dtype), ref.shape),
                                     params, states.params)
    return states.replace(params=stacked, ema=jax.tree_util.tree_map(jnp.array, stacked))


def init_from(states: TrainState, weights: str, mc: ModelConfig, cfg: EnvConfig) -> TrainState:
    """``states`` with params and EMA replaced by the weights of ``weights`` (every run).
    A model with more encoder / noise-model layers than ``weights`` is grown: the new layers
    start as the identity (``grow_params``), so training starts from the file's function."""
    from dare_jax.model.policy import grow_params
    from dare_jax.train.weights import load_weights

    mc_w, params, _ = load_weights(weights, cfg)
    if mc.coord_scale != 1.0 and not Path(weights).is_dir():
        raise DareError(f"--init {weights}: an exported file has coord_scale folded into its weights; "
                        f"initialise from the RUN folder instead")
    fresh = run_index(states, 0).params
    if mc_w.to_dict() != mc.to_dict():
        try:
            params = grow_params(params, fresh, mc_w, mc)
        except DareError as e:
            raise DareError(f"--init {weights}: its model config differs from this run's; {e}") from None
        print(f"--init {weights}: grown " + ", ".join(f"{k} {v} -> {getattr(mc, k)}" for k, v in mc_w.to_dict().items()
                                                     if getattr(mc, k) != v)
              + " (the new layers start as the identity)", flush=True)
    return with_params(states, params, f"--init {weights}")


def run_index(states, r: int):
    return jax.tree_util.tree_map(lambda x: x[r], states)


def corpus_fingerprint(manifests: list[dict]) -> dict:
    """What identifies a corpus whatever its path: episode and step counts and a hash of
    every episode's (index, map, seed, start, steps), in reading order. A resumed run must
    read the same samples to continue exactly."""
    eps = [[e.get(k) for k in ("index", "map", "seed", "start", "steps")] for m in manifests for e in m["episodes"]]
    digest = hashlib.sha256(json.dumps(eps).encode()).hexdigest()[:16]
    return {"episodes": len(eps), "steps": int(sum(e[4] or 0 for e in eps)), "sha256": digest}


def _check_config(run: Path, want: dict) -> None:
    have = json.loads((run / CONFIG_FILE).read_text())
    # fields added to the configs since the run was written take their defaults
    for key, cls in (("model", ModelConfig), ("train", TrainConfig), ("env", EnvConfig)):
        if isinstance(have.get(key), dict):
            try:
                have[key] = cls(**have[key]).to_dict() if cls is EnvConfig else cls.from_dict(have[key]).to_dict()
            except (TypeError, DareError, ValueError):
                pass
    for key in ("model", "train", "env", "corpus", "seed", "lr", "init", "teacher"):
        if key == "corpus" and "corpus" not in have:  # runs written before the fingerprint existed
            continue
        if have.get(key) != want.get(key):
            diff = ""
            if isinstance(have.get(key), dict) and isinstance(want.get(key), dict):
                diff = ", ".join(f"{k}: {have[key].get(k)} -> {want[key].get(k)}"
                                 for k in sorted(set(have[key]) | set(want[key])) if have[key].get(k) != want[key].get(k))
            raise DareError(f"{run} holds a run with another {key} ({diff or f'{have.get(key)} vs {want.get(key)}'}); "
                            f"choose another RUN folder")


# ---- logging -------------------------------------------------------------------------------

def plot_losses(run: Path) -> Path | None:
    f = run / "metrics.jsonl"
    if not f.is_file():
        return None
    recs = [json.loads(line) for line in f.read_text().splitlines() if line.strip()]
    tr = [(r["step"], r["loss"]) for r in recs if r["kind"] == "train"]
    va = [(r["step"], r["val_loss"]) for r in recs if r["kind"] == "val"]
    if not tr:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    ax.plot(*zip(*tr), lw=0.8, label="train (batch)")
    if va:
        ax.plot(*zip(*va), "o-", ms=3, label="validation (EMA)")
    ax.set_xlabel("step")
    ax.set_ylabel("diffusion MSE")
    ax.set_yscale("log")
    ax.legend(loc="upper left")
    acc = [(r["step"], r["val_hop_acc"]) for r in recs if r["kind"] == "val" and r.get("val_hop_acc") is not None]
    if acc:
        ax2 = ax.twinx()
        ax2.plot(*zip(*acc), "s--", ms=3, color="tab:green", label="hop = expert's (val)")
        ax2.set_ylabel("open-loop hop accuracy")
        ax2.set_ylim(0, 1)
        ax2.legend(loc="upper right")
    ax.set_title(run.name)
    fig.tight_layout()
    out = run / "loss.png"
    fig.savefig(out)
    plt.close(fig)
    return out


# ---- closed-loop check ------------------------------------------------------------------------

def closed_loop(mc: ModelConfig, cfg: EnvConfig, params, maps: str, n: int, seed: int) -> dict:
    """The policy drives ``n`` batched episodes on ``maps`` ("MAPS" or "MAPS@SKIP": leave the
    first SKIP maps out); mean distance of the finished ones and the success rate."""
    from dare_jax.maps.sources import resolve_maps
    from dare_jax.model.planner import make_dare
    from dare_jax.planners.rollout import rollout

    maps, _, skip = maps.partition("@")
    skip = int(skip or 0)
    names, free, start = resolve_maps(maps, cfg, skip + n)
    names, free, start = names[skip:], free[skip:], start[skip:]
    keys = jax.random.split(jax.random.key(seed), len(names))
    planner = make_dare(mc, cfg).with_params(params)
    st, _ = rollout(planner, keys, jnp.asarray(free), jnp.asarray(start), cfg, cfg.max_steps)
    dist, done = np.asarray(st.distance), np.asarray(st.done)
    return {"rollout_distance_m": float(dist[done].mean()) if done.any() else float("nan"),
            "rollout_success": float(done.mean()), "rollout_episodes": len(names)}


def _map_source(meta: dict) -> str | None:
    """A producer meta's map source: "MAPS@SKIP", a ``generated:`` spec, or None."""
    maps = meta.get("maps")
    if not maps:
        return None
    return str(maps) if str(maps).startswith("generated:") else f"{maps}@{int(meta.get('skip_maps', 0))}"


def default_rollout_maps(manifests: list[dict]) -> str | None:
    """The maps of the closed-loop checks when none are named: the one map source that every
    corpus (every part of a merged one too) was generated on, past the maps it left out; None
    when they name none or several."""
    sources = {_map_source(p) for m in manifests for p in part_metas(m.get("meta", {}))}
    return sources.pop() if len(sources) == 1 and None not in sources else None


def device_putter(shard):
    """Host arrays [D, ...] -> device arrays sharded over the D axis (each process of a
    multi-host run contributes the packs of its own devices)."""
    if shard is None:
        return jnp.asarray
    if jax.process_count() == 1:
        return lambda x: jax.device_put(x, shard)
    n_local = jax.local_device_count()
    lo = jax.process_index() * n_local

    def put(x):
        return jax.make_array_from_process_local_data(shard, np.asarray(x)[lo:lo + n_local], x.shape)

    return put


# ---- the phases of train -----------------------------------------------------------------------

@dataclasses.dataclass
class RunSpec:
    out: Path
    seed: int
    lr: float


@dataclasses.dataclass
class Plan:
    """What ``prepare_runs`` settles for a group of runs: the preset and its configs, the
    corpus (its manifests and readers), the device count and the closed-loop check's maps."""
    preset: str
    mc: ModelConfig
    tc: TrainConfig
    cfg: EnvConfig
    data: list[Path]
    manifests: list[dict]
    train_r: CorpusReader
    val_r: CorpusReader | None
    n_dev: int
    roll_maps: str | None
    teacher: "Teacher | None" = None
    created: list[Path] = dataclasses.field(default_factory=list)  # run folders this start made


@dataclasses.dataclass
class Teacher:
    """The model a distillation run learns from: its weights file, config and parameters."""
    path: str
    mc: ModelConfig
    params: dict


def file_sha256(path: Path) -> str:
    """A file's SHA-256 (a RUN folder: its config file's)."""
    p = Path(path)
    return hashlib.sha256((p / CONFIG_FILE if p.is_dir() else p).read_bytes()).hexdigest()[:16]


def load_teacher(path: str, cfg: EnvConfig) -> Teacher:
    """The teacher of a distillation run (an exported .npz or a RUN folder)."""
    from dare_jax.train.weights import load_weights

    tmc, params, _ = load_weights(path, cfg)
    return Teacher(str(path), tmc, params)


@dataclasses.dataclass
class Group:
    """The R runs of one ``train`` while they train; the phases update it in place: the
    stacked state, the steps ``start`` to ``end``, the pack capacity of the last step (see
    Prefetcher), the parameter count, the last validation numbers, the checkpoint managers
    and the logs."""
    runs: list[RunSpec]
    mgrs: list
    states: TrainState
    start: int
    end: int
    capacity: int
    n_params: int
    last_val: list[float]
    last_acc: list[float]
    logs: list[RunLog] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class Batches:
    """What ``make_batches`` builds: the training feed, the fixed validation batches (None
    without a validation split) and the host -> device putter."""
    feed: Prefetcher
    val: list | None
    put: Callable


@dataclasses.dataclass
class Meter:
    """The step metrics since the last train record, and when that record was written."""
    acc: list = dataclasses.field(default_factory=list)
    seen_t: float = dataclasses.field(default_factory=time.perf_counter)


def configs(config: str, overrides: dict | None, steps: int | None,
            model: ModelConfig | None = None) -> tuple[ModelConfig, TrainConfig]:
    """The preset's model and train configs with ``overrides`` (fields of either) and
    ``steps`` applied; an unknown field is an error. ``model`` replaces the preset's model
    config (a distillation run's is its teacher's)."""
    mc, tc = preset(config)
    mc = mc if model is None else model
    if overrides:
        mfields = {f.name for f in dataclasses.fields(ModelConfig)}
        unknown = set(overrides) - mfields - {f.name for f in dataclasses.fields(TrainConfig)}
        if unknown:
            raise DareError(f"unknown config fields {sorted(unknown)} (ModelConfig or TrainConfig fields)")
        mc = dataclasses.replace(mc, **{k: v for k, v in overrides.items() if k in mfields})
        tc = dataclasses.replace(tc, **{k: v for k, v in overrides.items() if k not in mfields})
    if steps is not None:
        tc = dataclasses.replace(tc, steps=int(steps))
    return mc, tc


def prepare_run_folder(out: Path, want: dict, resume: bool) -> bool:
    """Creates ``out`` and writes ``want`` as its config, or checks that the config already
    there is ``want`` (which needs ``resume``); a non-empty folder without one cannot be resumed.
    Returns whether it wrote the config (a new run)."""
    from dare_jax.runs.runtime import sync_processes

    out.mkdir(parents=True, exist_ok=True)
    write = False
    if (out / CONFIG_FILE).is_file():
        _check_config(out, want)
        if not resume:
            raise DareError(f"{out} already holds this run; pass --resume to continue it")
    elif resume and any(out.iterdir()):
        raise DareError(f"{out} is not a training run folder (no {CONFIG_FILE}); cannot --resume")
    else:
        write = True
    sync_processes(f"checked {out}")  # every process of a multi-process run checks before process 0 writes
    if write and is_primary():
        (out / CONFIG_FILE).write_text(json.dumps(want, indent=2))
    sync_processes(f"prepared {out}")
    return write


def discard_new_runs(folders: list[Path]) -> None:
    """Takes back what ``prepare_run_folder`` and the checkpoint managers wrote for new runs
    that never trained a step (their config; the folders, when nothing else is in them), so
    that a start refused for its input (a bad ``--init`` file) leaves no run that blocks the
    corrected command. Returns nothing."""
    if not is_primary():
        return
    for out in folders:
        (out / CONFIG_FILE).unlink(missing_ok=True)
        for d in (out / "checkpoints", out):
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()


def prepare_runs(config: str, data: list[Path], runs: list[RunSpec], *, steps: int | None, resume: bool,
                 overrides: dict | None, init: str | None, rollout_maps: str | None,
                 teacher: str | None = None) -> Plan:
    """Settles the configs, opens and checks the corpus (its action size, enough training
    samples, the batch divisible by the devices) and prepares each run's folder, its config
    carrying the corpus fingerprint. With a ``teacher`` (distillation) the model config is
    the teacher's with ``overrides`` applied (the student samples in its ``ddim_steps`` and
    predicts the clean sample) and ``teacher_steps`` defaults to the teacher's own DDIM
    steps. Returns the Plan."""
    data = [Path(p) for p in data]
    cfg, manifests = corpus_config(data)
    tea = None
    if teacher is not None:
        if init:
            raise DareError("a distillation run starts from its teacher: leave out --init")
        tea = load_teacher(teacher, cfg)
        thinner = int((overrides or {}).get("enc_layers", tea.mc.enc_layers)) < tea.mc.enc_layers
        mc, tc = configs(config, {"prediction": "sample", "teacher_steps": tea.mc.ddim_steps,
                                  **({"distill_features": THIN_ENCODER_FEATURES} if thinner else {}), **(overrides or {})},
                         steps, model=tea.mc)
        if not 0 < tc.teacher_steps <= tea.mc.diffusion_steps:
            raise DareError(f"teacher_steps must lie in 1..{tea.mc.diffusion_steps} (the teacher's diffusion "
                            f"steps), got {tc.teacher_steps}")
        for f in dataclasses.fields(ModelConfig):
            if f.name not in ("ddim_steps", "prediction", "noise_layers", "enc_layers") and \
                    getattr(mc, f.name) != getattr(tea.mc, f.name):
                raise DareError(f"a student keeps its teacher's model except ddim_steps, prediction and fewer "
                                f"noise-model or encoder layers: {f.name} {getattr(tea.mc, f.name)} -> {getattr(mc, f.name)}")
        for field, flag, what in (("noise_layers", "--noise-layers", "noise-model"),
                                  ("enc_layers", "--encoder-layers", "encoder")):
            if not 1 <= getattr(mc, field) <= getattr(tea.mc, field):
                raise DareError(f"{flag} {getattr(mc, field)}: a student has 1 to {getattr(tea.mc, field)} {what} "
                                f"layers (its teacher's)")
        if mc.enc_layers < tea.mc.enc_layers and tc.encoder_frozen:
            raise DareError(f"--encoder-layers {mc.enc_layers}: a student with fewer encoder layers than its teacher "
                            f"trains its encoder; distill_features must be positive")
    else:
        mc, tc = configs(config, overrides, steps)
        if tc.teacher_steps:
            raise DareError(f"teacher_steps {tc.teacher_steps} needs a teacher: use `dare-jax distill`")
    if mc.action_dim != 2 * (2 * cfg.neighbour_radius + 1):
        raise DareError(f"corpus {data[0]}: neighbour_radius {cfg.neighbour_radius} needs action_dim "
                        f"{2 * (2 * cfg.neighbour_radius + 1)}, the {config!r} model has {mc.action_dim}")
    n_dev = jax.device_count()
    if tc.batch_size % n_dev:
        raise DareError(f"batch size {tc.batch_size} is not divisible by the {n_dev} devices")
    train_r = CorpusReader(data, cfg, "train", tc.val_fraction, pad_end=True, cache_shards=64)
    val_r = CorpusReader(data, cfg, "val", tc.val_fraction, pad_end=True, cache_shards=8) \
        if any(is_val_episode([e["index"] for m in manifests for e in m["episodes"]], tc.val_fraction)) else None
    train_r.verify()
    if len(train_r) < tc.batch_size:
        raise DareError(f"corpus {data[0]}: {len(train_r)} training samples, fewer than one batch of {tc.batch_size}")
    created = []
    for r in runs:
        want = {"preset": config, "model": mc.to_dict(), "train": tc.to_dict(), "env": cfg.to_dict(),
                "data": [str(p) for p in data], "corpus": corpus_fingerprint(manifests), "seed": r.seed, "lr": r.lr}
        if init:
            want["init"] = str(init)
        if tea is not None:
            want["teacher"] = {"path": tea.path, "sha256": file_sha256(Path(tea.path)), "model": tea.mc.to_dict()}
        if prepare_run_folder(r.out, want, resume):
            created.append(r.out)
    roll_maps = rollout_maps if rollout_maps is not None else default_rollout_maps(manifests)
    if tc.rollout_every and roll_maps is None and is_primary():
        print(f"dare-jax: no closed-loop checks (every {tc.rollout_every} steps): the corpora name no single map "
              "source; --rollout-maps MAPS names one", file=sys.stderr, flush=True)
    return Plan(config, mc, tc, cfg, data, manifests, train_r, val_r, n_dev, roll_maps, tea, created)


def restore_or_init(plan: Plan, runs: list[RunSpec], *, resume: bool, init: str | None,
                    stop_at: int | None) -> Group:
    """Fresh states from each run's seed and peak lr, their weights replaced by ``init``'s if
    given; with ``resume``, the runs' latest checkpoints instead (all at one step) and the
    pack capacity saved with them. Returns the Group, to train up to ``stop_at`` (at most
    the configured steps)."""
    mc, tc, cfg = plan.mc, plan.tc, plan.cfg
    mgrs = [ckpt.manager(r.out, tc.keep_best) for r in runs]
    states = new_states(mc, tc, cfg, [r.seed for r in runs], [r.lr for r in runs])
    if init:
        states = init_from(states, init, mc, cfg)
    if plan.teacher is not None:  # the student starts as its teacher (or some of its noise-model layers)
        tmc = plan.teacher.mc
        start = thin_params(plan.teacher.params, tmc,
                            dataclasses.replace(tmc, noise_layers=mc.noise_layers, enc_layers=mc.enc_layers))
        states = with_params(states, start, f"teacher {plan.teacher.path}")
        plan.teacher.params = place_state(plan.teacher.params)
    states = place_state(states)  # the same state on every device of every process
    start, capacity = 0, 0
    if resume and any(m.latest_step() is not None for m in mgrs):
        abstract = abstract_state_for(mc, tc, cfg)  # restored replicated over every process (ckpt.placed)
        got = [ckpt.restore_newest_intact(functools.partial(ckpt.manager, r.out, tc.keep_best), abstract)
               for r in runs]
        mgrs = [g[0] for g in got]
        latest = [g[2] for g in got]
        if len(set(latest)) != 1:
            raise DareError(f"runs of this group stopped at different steps {latest}; resume them one by one")
        if latest[0] is not None:
            states = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[g[1] for g in got])
            start = int(latest[0])
            saved = mgrs[0].metrics(start) or {}
            capacity = int(saved.get("pack_capacity", 0))
    end = tc.steps if stop_at is None else min(stop_at, tc.steps)
    n_params = count_params(run_index(states, 0).params)
    return Group(runs, mgrs, states, start, end, capacity, n_params, [math.nan] * len(runs), [math.nan] * len(runs))


def make_batches(plan: Plan, group: Group) -> Batches:
    """The fixed validation batches and the training feed from the group's start step and
    pack capacity (the first run's seed orders the samples). Returns the Batches."""
    from dare_jax.runs.runtime import batch_sharding

    tc = plan.tc
    val = fixed_batches(plan.val_r, tc.batch_size, tc.val_batches, 0, plan.n_dev, tc.node_bucket) \
        if plan.val_r else None
    put = device_putter(batch_sharding())
    feed = Prefetcher(plan.train_r, tc.batch_size, group.runs[0].seed, group.start, plan.n_dev, tc.node_bucket,
                      augment=tc.augment, capacity=group.capacity)
    return Batches(feed, val, put)


def validate(plan: Plan, group: Group, batches: Batches, step: int):
    """Validation loss and hop accuracy of each run's EMA weights (and, with a hop head,
    the head's accuracy), logged at ``step``. Returns the losses [R], or None without a
    validation split."""
    if batches.val is None:
        return None
    tea = plan.teacher
    eval_fn = make_eval_loss(plan.mc, plan.tc, tea.mc) if tea else make_eval_loss(plan.mc)
    hops_fn, put = make_eval_hops(plan.mc), batches.put
    tot, hits, head_hits = (np.zeros(len(group.runs)) for _ in range(3))
    for packs, actions in batches.val:
        g, a = FlatGraph(**jax.tree_util.tree_map(put, packs)), put(actions)
        tot += np.asarray(eval_fn(group.states.ema, g, a, jax.random.key(1), *([tea.params] if tea else [])))
        hop, head = hops_fn(group.states.ema, g, a, jax.random.key(2))
        hits, head_hits = hits + np.asarray(hop), head_hits + np.asarray(head)
    v, h = tot / len(batches.val), hits / len(batches.val)
    for i, log in enumerate(group.logs):
        log.write("val", step, {"val_loss": v[i], "val_hop_acc": h[i],
                                **({"val_head_acc": head_hits[i] / len(batches.val)} if plan.mc.hop_loss > 0 else {})})
        group.last_acc[i] = float(h[i])
    return v


def checkpoint(plan: Plan, group: Group, batches: Batches, step: int) -> None:
    """Validates, then saves each run's state with its validation loss (0 without a split)
    and the pack capacity reached. Returns nothing."""
    v = validate(plan, group, batches, step)
    for i, m in enumerate(group.mgrs):
        group.last_val[i] = float(v[i]) if v is not None else math.nan
        ckpt.save(m, run_index(group.states, i), {"val_loss": group.last_val[i] if v is not None else 0.0,
                                                  "pack_capacity": group.capacity})


def log_train(plan: Plan, group: Group, meter: Meter, done: int, bar) -> None:
    """Writes each run's train record (the mean of the metrics since the last one, samples a
    second) at step ``done`` and shows the loss on the progress bar; a non-finite loss is an
    error. Returns nothing; the meter starts afresh."""
    tc = plan.tc
    m = jax.tree_util.tree_map(lambda *x: np.mean(np.stack([np.asarray(v) for v in x]), 0), *meter.acc)
    if not np.all(np.isfinite(m["loss"])):
        raise DareError(f"training diverged at step {done}: loss {m['loss']}")
    now = time.perf_counter()
    sps = len(meter.acc) * tc.batch_size / max(now - meter.seen_t, 1e-9)
    meter.seen_t, meter.acc = now, []
    for i, log in enumerate(group.logs):
        log.write("train", done, {"loss": m["loss"][i], "grad_norm": m["grad_norm"][i], "lr": m["lr"][i],
                                  "samples_per_s": sps, "samples_seen": done * tc.batch_size})
    bar.set_postfix(loss=f"{float(np.mean(m['loss'])):.4f}", sps=f"{sps:.1f}")


def evaluate_and_checkpoint(plan: Plan, group: Group, batches: Batches, meter: Meter, done: int, bar) -> None:
    """What follows step ``done``: the train record every ``log_every`` steps and at the end,
    a validated checkpoint every ``ckpt_every`` steps (the last one is ``final_checkpoint``'s)
    and the closed-loop check every ``rollout_every`` steps. Returns nothing."""
    tc = plan.tc
    if done % tc.log_every == 0 or done == group.end:
        log_train(plan, group, meter, done, bar)
    if done % tc.ckpt_every == 0 and done != group.end:
        checkpoint(plan, group, batches, done)
    if plan.roll_maps and tc.rollout_every and done % tc.rollout_every == 0 and is_primary():
        for i, log in enumerate(group.logs):  # process 0 alone, on its own copy of the weights
            log.write("rollout", done, closed_loop(plan.mc, plan.cfg, process_local(run_index(group.states, i).ema),
                                                   plan.roll_maps, tc.rollout_episodes, group.runs[i].seed))


def step_loop(plan: Plan, group: Group, batches: Batches, bar) -> None:
    """Takes the steps ``group.start`` to ``group.end``, each followed by
    ``evaluate_and_checkpoint``. Returns nothing; the group holds the state reached."""
    tea = plan.teacher
    step_fn = make_train_step(plan.mc, plan.tc, tea.mc) if tea else make_train_step(plan.mc, plan.tc)
    put, meter, extra = batches.put, Meter(), ([tea.params] if tea else [])
    from dare_jax.core.stop import check_stop

    for step in range(group.start, group.end):
        check_stop()
        packs, actions = next(batches.feed)
        group.capacity = int(packs["feats"].shape[-2])
        group.states, metrics = step_fn(group.states, FlatGraph(**jax.tree_util.tree_map(put, packs)), put(actions),
                                        *extra)
        meter.acc.append(metrics)
        evaluate_and_checkpoint(plan, group, batches, meter, step + 1, bar)
        bar.update(1)


def final_checkpoint(plan: Plan, group: Group, batches: Batches) -> None:
    """A validated checkpoint at ``group.end``, unless no step was taken and one is there
    already. Returns nothing."""
    if group.end > group.start or not any(m.latest_step() == group.end for m in group.mgrs):
        checkpoint(plan, group, batches, group.end)


@contextlib.contextmanager
def interruptible(plan: Plan, group: Group, batches: Batches, progress: bool):
    """Around the steps: SIGTERM raises KeyboardInterrupt as Ctrl-C does, and on either the
    step reached is checkpointed (unless no step was taken or it is saved already; resuming
    from it is as exact as from any other; a second interrupt does not abort the save)
    before the interrupt goes on. Closes the feed, the progress bar and the logs at the end.
    Yields the progress bar."""
    from dare_jax.runs.runtime import interrupts_held, sigterm_as_interrupt

    runs = group.runs
    bar = tqdm(total=group.end, initial=group.start,
               desc=f"train {runs[0].out.name}" + (f" (+{len(runs) - 1})" if len(runs) > 1 else ""),
               unit="step", dynamic_ncols=True, disable=not progress)
    restore_sigterm = sigterm_as_interrupt()
    try:
        yield bar
    except KeyboardInterrupt:
        done = int(np.asarray(group.states.step).reshape(-1)[0])
        if done > group.start and not any(m.latest_step() == done for m in group.mgrs):
            print(f"\ninterrupted: saving step {done} (continue with --resume)", file=sys.stderr)
            with interrupts_held(f"step {done}"):
                checkpoint(plan, group, batches, done)
        raise
    finally:
        restore_sigterm()
        batches.feed.close()
        bar.close()
        for log in group.logs:
            log.close()


def finish(plan: Plan, group: Group, wall: float) -> list[dict]:
    """Plots each run's loss curves (``loss.png``). Returns one summary per run: the step
    reached, samples seen, parameter count, last validation numbers, wall time and devices."""
    out = []
    for i, r in enumerate(group.runs):
        if is_primary():
            plot_losses(r.out)
        out.append({"run": str(r.out), "step": group.end, "samples_seen": group.end * plan.tc.batch_size,
                    "params": group.n_params, "val_loss": group.last_val[i], "val_hop_acc": group.last_acc[i],
                    "wall_s": round(wall, 1), "devices": plan.n_dev, "seed": r.seed, "lr": r.lr})
    return out


# ---- the loop ----------------------------------------------------------------------------------

def train(config: str, data: list[Path], runs: list[RunSpec], steps: int | None = None, resume: bool = False,
          stop_at: int | None = None, overrides: dict | None = None, rollout_maps: str | None = None,
          progress: bool = True, init: str | None = None, teacher: str | None = None) -> list[dict]:
    """Train R runs that share shapes (one ``train`` is R = 1) on one corpus; returns summaries.

    ``init`` (an exported ``.npz`` or a RUN folder, its best checkpoint) starts the weights
    and their EMA from a trained model of the same config (fine-tuning, e.g. on DAgger
    data); the optimiser, schedule and step count start afresh.

    ``teacher`` (an exported .npz or a RUN folder) makes the runs distillations of it
    (``TrainConfig.teacher_steps`` > 0, see ``dare_jax.train.step``): each starts as the
    teacher and learns to sample as it does in the model's ``ddim_steps``.

    The phases: ``prepare_runs`` (configs, corpus, run folders), ``restore_or_init``
    (states), ``make_batches`` (feed, validation batches), ``step_loop`` (with
    ``evaluate_and_checkpoint`` after each step) and ``final_checkpoint`` inside
    ``interruptible`` (Ctrl-C or SIGTERM saves the step reached), then ``finish`` (loss
    plots, summaries)."""
    plan = prepare_runs(config, data, runs, steps=steps, resume=resume, overrides=overrides, init=init,
                        rollout_maps=rollout_maps, teacher=teacher)
    try:
        group = restore_or_init(plan, runs, resume=resume, init=init, stop_at=stop_at)
    except DareError:
        discard_new_runs(plan.created)
        raise
    batches = make_batches(plan, group)
    group.logs = [RunLog(r.out) for r in runs]
    t0 = time.perf_counter()
    with interruptible(plan, group, batches, progress) as bar:
        step_loop(plan, group, batches, bar)
        final_checkpoint(plan, group, batches)
    return finish(plan, group, wall=time.perf_counter() - t0)
