"""``dare-jax train-rl``: ARiADNE's soft actor-critic training loop.

One iteration (jitted whole): every one of ``n_envs`` environments takes ``collect_steps``
hops under the current policy (``collect``), then, once the replay holds ``warmup``
transitions, ``updates`` SAC updates on uniform replay batches (``sac``). The whole
training state (networks, optimisers, temperature, targets, environments, replay,
episode statistics, key) is one pytree saved by orbax, and iteration i's randomness is
``fold_in(key, i)``, so a run stopped at iteration n and resumed reaches the same state as
one that never stopped (tested).

RUN folder::

    config.json        preset, RL and env configs, maps, seed
    metrics.jsonl      one JSON object per log (``RunLog`` of the DARE training loop)
    tb/                TensorBoard events
    checkpoints/       orbax: the latest full training state
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import struct
from tqdm.auto import tqdm

from dare_jax.core.config import EnvConfig
from dare_jax.core.errors import DareError
from dare_jax.env.env import EnvState
from dare_jax.rl import replay as R
from dare_jax.rl.collect import EpisodeStats, collect_step, reset_envs
from dare_jax.rl.config import RLConfig, rl_preset
from dare_jax.rl.networks import dummy_obs
from dare_jax.rl.sac import SACState, init_sac, sac_update
from dare_jax.runs import checkpoints as ckpt
from dare_jax.runs.runlog import RunLog
from dare_jax.core.stop import check_stop
from dare_jax.runs.runtime import interrupts_held, sigterm_as_interrupt

CONFIG_FILE = "config.json"


@struct.dataclass
class RLState:
    step: jax.Array  # int32 iterations done
    sac: SACState
    envs: EnvState  # [n_envs]
    replay: R.Replay
    stats: EpisodeStats
    key: jax.Array  # the run's base key (iteration i uses fold_in(key, i))
    env_steps: jax.Array  # int32 hops collected


def _example_transition(cfg: EnvConfig) -> dict:
    o = dummy_obs(cfg)
    return {"obs": o, "action": jnp.int32(0), "reward": jnp.float32(0), "next_obs": o, "done": jnp.bool_(False)}


def init_state(rc: RLConfig, cfg: EnvConfig, seed: int, pool_free, pool_start) -> RLState:
    """A fresh run (jitted: one compiled program, distinct output buffers for donation)."""
    return _init_state(rc, cfg, jnp.int32(seed), pool_free, pool_start)


@functools.partial(jax.jit, static_argnums=(0, 1))
def _init_state(rc: RLConfig, cfg: EnvConfig, seed, pool_free, pool_start) -> RLState:
    k_net, k_env, k_run = jax.random.split(jax.random.key(seed), 3)
    return RLState(step=jnp.int32(0), sac=init_sac(rc, cfg, k_net, dummy_obs(cfg)),
                   envs=reset_envs(k_env, pool_free, pool_start, rc.n_envs, cfg),
                   replay=R.init(_example_transition(cfg), rc.replay_size), stats=EpisodeStats.zeros(rc.n_envs),
                   key=k_run, env_steps=jnp.int32(0))


def abstract_state(rc: RLConfig, cfg: EnvConfig) -> RLState:
    free = jax.ShapeDtypeStruct((1, cfg.map_h, cfg.map_w), jnp.bool_)
    start = jax.ShapeDtypeStruct((1, 2), jnp.int32)
    return jax.eval_shape(lambda f, s: _init_state(rc, cfg, jnp.int32(0), f, s), free, start)


def iteration(rc: RLConfig, cfg: EnvConfig, st: RLState, pool_free, pool_start):
    """Collect ``collect_steps`` hops of every environment, then (after warm-up) ``updates`` SAC updates."""
    key = jax.random.fold_in(st.key, st.step)
    k_col, k_upd = jax.random.split(key)

    def col(carry, k):
        envs, buf, stats = carry
        return collect_step(rc, cfg, st.sac.policy, envs, buf, stats, k, pool_free, pool_start), None

    (envs, buf, stats), _ = jax.lax.scan(col, (st.envs, st.replay, st.stats), jax.random.split(k_col, rc.collect_steps))

    def train(sac):
        def upd(sac, k):
            return sac_update(rc, cfg, sac, R.sample(buf, k, rc.batch_size))

        return jax.lax.scan(upd, sac, jax.random.split(k_upd, rc.updates))

    def skip(sac):  # warming up: no update, NaN metrics
        shapes = jax.eval_shape(train, sac)[1]
        return sac, jax.tree_util.tree_map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), shapes)

    if rc.updates > 0:
        sac, m = jax.lax.cond(buf.size >= max(rc.warmup, 1), train, skip, st.sac)
        m = jax.tree_util.tree_map(lambda x: x.mean(), m)
    else:
        sac, m = st.sac, {}
    st = st.replace(step=st.step + 1, sac=sac, envs=envs, replay=buf, stats=stats,
                    env_steps=st.env_steps + rc.n_envs * rc.collect_steps)
    return st, m


@functools.lru_cache(maxsize=None)
def make_iteration(rc: RLConfig, cfg: EnvConfig):
    return jax.jit(functools.partial(iteration, rc, cfg), donate_argnums=(0,))


# ---- run folders ------------------------------------------------------------------------------

def read_run_config(run: Path) -> tuple[RLConfig, EnvConfig, dict]:
    f = Path(run) / CONFIG_FILE
    if not f.is_file():
        raise DareError(f"{run} is not a train-rl run folder (no {CONFIG_FILE})")
    try:
        d = json.loads(f.read_text())
        if d.get("kind") != "ariadne":
            raise DareError(f"{run} is not a train-rl (ARiADNE) run folder")
        return RLConfig.from_dict(d["rl"]), EnvConfig(**d["env"]), d
    except (KeyError, TypeError, ValueError) as e:
        raise DareError(f"{f} is not a valid train-rl run config ({e})") from None


def manager(run: Path) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=1, enable_async_checkpointing=False, create=True)
    return ocp.CheckpointManager(Path(run).absolute() / "checkpoints", options=opts)


def _postfix(vals: dict) -> str:
    """The progress bar's summary of a log record: env steps/s, success, distance, losses."""
    keys = (("env_steps_per_s", "sps", ".0f"), ("success_rate", "ok", ".2f"), ("episode_distance_m", "m", ".0f"),
            ("q_loss", "q", ".3g"), ("policy_loss", "pi", ".3g"))
    return " ".join(f"{short}={vals[k]:{fmt}}" for k, short, fmt in keys
                    if isinstance(vals.get(k), float) and math.isfinite(vals[k]))


def load_policy(run: Path, cfg: EnvConfig | None = None):
    """(RLConfig, env config of the run, policy params, info) of the latest checkpoint of a RUN folder."""
    from dare_jax.model.export import check_graph

    rc, env_cfg, _ = read_run_config(run)
    check_graph(env_cfg.to_dict(), cfg, str(run))
    mgr = manager(run)
    st = ckpt.restore(mgr, abstract_state(rc, env_cfg))
    info = {"run": str(run), "step": int(st.step), "env_steps": int(st.env_steps), "updates": int(st.sac.updates)}
    return rc, env_cfg, jax.tree_util.tree_map(jnp.asarray, st.sac.policy), info


def _stat_totals(s: EpisodeStats) -> tuple[int, int, float, float]:
    return int(s.episodes), int(s.successes), float(s.distance), float(s.returns)


def _resolve_config(config: str, overrides: dict | None) -> RLConfig:
    rc = rl_preset(config)
    if overrides:
        names = {f.name for f in dataclasses.fields(RLConfig)}
        unknown = set(overrides) - names
        if unknown:
            raise DareError(f"unknown RL config fields {sorted(unknown)}")
        rc = dataclasses.replace(rc, **overrides)
    return rc


SPEED_FIELDS = ("pack_rows", "pack_levels")  # RL config fields that change speed, not the function


def _identity(key: str, value):
    """What must match for ``--resume``: the RL config without its speed-only fields (a
    run started before such a field existed resumes with the requested value)."""
    if key == "rl" and isinstance(value, dict):
        return {k: v for k, v in value.items() if k not in SPEED_FIELDS}
    return value


def train_rl(config: str, out: Path, steps: int, seed: int = 0, maps: str | None = None, resume: bool = False,
             stop_at: int | None = None, overrides: dict | None = None, progress: bool = True,
             skip_maps: int = 0) -> dict:
    """Train ARiADNE for ``steps`` iterations (``stop_at``: end this session at that iteration)
    on the maps of ``maps`` after its first ``skip_maps`` (string order)."""
    from dare_jax.maps.sources import resolve_maps

    if steps <= 0:
        raise DareError(f"--steps must be positive, got {steps}")
    if skip_maps < 0:
        raise DareError(f"--skip-maps must be >= 0, got {skip_maps}")
    rc = _resolve_config(config, overrides)
    cfg = rc.env_config()
    maps = maps or rc.maps
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    want = {"kind": "ariadne", "preset": config, "rl": rc.to_dict(), "env": cfg.to_dict(), "maps": maps,
            "skip_maps": skip_maps, "seed": seed}
    f = out / CONFIG_FILE
    mgr = manager(out)
    if f.is_file():
        have = json.loads(f.read_text())
        have.setdefault("skip_maps", 0)  # runs from before --skip-maps used every map
        for key in ("kind", "rl", "env", "maps", "skip_maps", "seed"):
            if _identity(key, have.get(key)) != _identity(key, want[key]):
                raise DareError(f"{out} holds a run with another {key} ({have.get(key)} vs {want[key]}); "
                                f"choose another RUN folder")
        if not resume and mgr.latest_step() is not None:  # no checkpoint: nothing to keep
            raise DareError(f"{out} already holds this run; pass --resume to continue it")
    elif resume and any(out.iterdir()):
        raise DareError(f"{out} is not a train-rl run folder (no {CONFIG_FILE}); cannot --resume")

    names, free, start = resolve_maps(maps, cfg)
    if skip_maps >= len(names):
        raise DareError(f"--skip-maps {skip_maps} leaves none of the {len(names)} maps of {maps}")
    free, start = free[skip_maps:], start[skip_maps:]
    pool_free, pool_start = jnp.asarray(free), jnp.asarray(start, jnp.int32)
    st = None
    if resume and mgr.latest_step() is not None:
        mgr, st, _ = ckpt.restore_newest_intact(functools.partial(manager, out), abstract_state(rc, cfg))
    if st is None:
        st = init_state(rc, cfg, seed, pool_free, pool_start)
    if not f.is_file():  # written once the set-up worked: a failed start leaves no run behind
        f.write_text(json.dumps(want, indent=2))
    first = int(st.step)
    end = steps if stop_at is None else min(int(stop_at), steps)
    it = make_iteration(rc, cfg)
    log = RunLog(out)
    acc: list[dict] = []
    t_log, steps_log = time.perf_counter(), int(st.env_steps)
    t0 = time.perf_counter()
    last: dict = {}
    prev = _stat_totals(st.stats)
    restore_sigterm = sigterm_as_interrupt()
    bar = tqdm(total=end, initial=first, desc=f"train-rl {out.name}", unit="it", dynamic_ncols=True,
               disable=not progress)
    try:
        for i in range(first, end):
            check_stop()
            st, m = it(st, pool_free, pool_start)
            acc.append(m)
            done = i + 1
            if done % rc.log_every == 0 or done == end:
                jax.block_until_ready(st.env_steps)
                now = time.perf_counter()
                env_steps = int(st.env_steps)
                vals = {k: float(np.nanmean([float(a[k]) for a in acc])) if any(np.isfinite(float(a[k])) for a in acc)
                        else math.nan for k in (acc[0] if acc else {})}
                cur = _stat_totals(st.stats)
                n_ep, n_ok, dist, rets = (c - p for c, p in zip(cur, prev))
                prev = cur
                sps = (env_steps - steps_log) / max(now - t_log, 1e-9)
                vals.update({"env_steps": env_steps, "env_steps_per_s": sps,
                             "updates": int(st.sac.updates), "replay_size": int(st.replay.size),
                             "log_alpha": float(st.sac.log_alpha), "episodes": n_ep,
                             "success_rate": n_ok / n_ep if n_ep else math.nan,
                             "episode_return": rets / n_ep if n_ep else math.nan,
                             "episode_distance_m": dist / n_ok if n_ok else math.nan})
                log.write("train", done, vals)
                last = vals
                acc, t_log, steps_log = [], time.perf_counter(), env_steps
                bar.set_postfix_str(_postfix(vals), refresh=False)
            bar.update(1)
            if done % rc.ckpt_every == 0 or done == end:
                ckpt.save(mgr, st, {})
    except KeyboardInterrupt:
        # Ctrl-C or SIGTERM: keep the iterations since the last checkpoint, then stop
        done = int(st.step)
        if done > first and mgr.latest_step() != done:
            print(f"\ninterrupted: saving iteration {done} (continue with --resume)", file=sys.stderr)
            with interrupts_held(f"iteration {done}"):
                ckpt.save(mgr, st, {})
        raise
    finally:
        restore_sigterm()
        bar.close()
        log.close()
    return {"run": str(out), "step": int(st.step), "env_steps": int(st.env_steps), "updates": int(st.sac.updates),
            "wall_s": round(time.perf_counter() - t0, 1), "last": last}
