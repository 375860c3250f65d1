"""orbax checkpoints of a run: the latest and the best k by validation loss.

``RUN/checkpoints/<step>/`` holds the full train state of one run (no run axis) and its
metrics; the preservation policy keeps the newest checkpoint and the ``keep_best`` ones with
the lowest validation loss.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as cm

from dare_jax.errors import DareError


def manager(run: Path, keep_best: int) -> ocp.CheckpointManager:
    policy = cm.AnyPreservationPolicy([
        cm.LatestN(n=1),
        cm.BestN(get_metric_fn=lambda m: -float(m["val_loss"]), n=keep_best, keep_checkpoints_without_metrics=False),
    ])
    # best_fn makes orbax store each checkpoint's metrics (the policy ranks by them)
    opts = ocp.CheckpointManagerOptions(preservation_policy=policy, best_fn=lambda m: float(m["val_loss"]),
                                        best_mode="min", enable_async_checkpointing=False, create=True)
    return ocp.CheckpointManager(Path(run).absolute() / "checkpoints", options=opts)


def save(mgr: ocp.CheckpointManager, state, metrics: dict) -> None:
    step = int(state.step)
    mgr.save(step, args=ocp.args.StandardSave(state), metrics={k: float(v) for k, v in metrics.items()}, force=True)
    mgr.wait_until_finished()


def restore(mgr: ocp.CheckpointManager, abstract_state, step: int | None = None):
    step = mgr.latest_step() if step is None else step
    if step is None:
        raise DareError(f"no checkpoint in {mgr.directory}")
    try:
        return mgr.restore(step, args=ocp.args.StandardRestore(abstract_state))
    except Exception as e:  # noqa: BLE001 - orbax raises many kinds on a damaged checkpoint
        raise DareError(f"checkpoint {mgr.directory}/{step} cannot be restored "
                        f"({type(e).__name__}: {str(e).splitlines()[0][:200]})") from None


def best_step(mgr: ocp.CheckpointManager) -> int | None:
    best = None
    for s in mgr.all_steps():
        m = mgr.metrics(s) if hasattr(mgr, "metrics") else None
        if m and "val_loss" in m and (best is None or m["val_loss"] < best[1]):
            best = (s, m["val_loss"])
    return None if best is None else best[0]


def load_run_params(run: Path, cfg=None, which: str = "best", ema: bool = True):
    """(ModelConfig, params, info) of a training run folder (EMA weights of its best checkpoint)."""
    from dare_jax.train.loop import abstract_state_for, read_run_config

    mc, tc, env_cfg, _ = read_run_config(run)
    if cfg is not None:
        from dare_jax.model.export import check_graph

        check_graph(env_cfg.to_dict(), cfg, str(run))
    mgr = manager(run, tc.keep_best)
    step = best_step(mgr) if which == "best" else None
    step = mgr.latest_step() if step is None else step
    state = restore(mgr, abstract_state_for(mc, tc, env_cfg), step)
    params = state.ema if ema else state.params
    return mc, jax.tree_util.tree_map(jnp.asarray, params), {
        "run": str(run), "step": int(state.step), "ema": ema,
        "metrics": mgr.metrics(step) if hasattr(mgr, "metrics") else None}
