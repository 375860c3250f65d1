"""orbax checkpoints of a run: the latest and the best k by validation loss.

``RUN/checkpoints/<step>/`` holds the full train state of one run (no run axis) and its
metrics; the preservation policy keeps the newest checkpoint and the ``keep_best`` ones with
the lowest validation loss.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Callable

import orbax.checkpoint as ocp
from orbax.checkpoint import checkpoint_managers as cm

from dare_jax.core.errors import DareError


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


def _why(e: Exception) -> str:
    return f"{type(e).__name__}: {(str(e).splitlines() or [''])[0][:200]}"


def placed(abstract_state):
    """``abstract_state`` with where to restore each array: ``runs.runtime.state_sharding()``
    (the one device, or every device of every process, replicated), where fresh states go
    too. A checkpoint then restores whatever topology wrote it (one process or several, one
    device or many)."""
    import jax

    from dare_jax.runs.runtime import state_sharding

    where = state_sharding()

    def one(x):
        if isinstance(x, jax.ShapeDtypeStruct) and getattr(x, "sharding", None) is None:
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=where)
        return x

    return jax.tree_util.tree_map(one, abstract_state)


def restore(mgr: ocp.CheckpointManager, abstract_state, step: int | None = None):
    abstract_state = placed(abstract_state)
    step = mgr.latest_step() if step is None else step
    if step is None:
        raise DareError(f"no checkpoint in {mgr.directory}")
    try:
        return mgr.restore(step, args=ocp.args.StandardRestore(abstract_state))
    except Exception as e:  # noqa: BLE001 - orbax raises many kinds on a damaged checkpoint
        raise DareError(f"checkpoint {mgr.directory}/{step} cannot be restored ({_why(e)})") from None


DAMAGED_DIR = "checkpoints-damaged"  # beside checkpoints/: where a damaged step is kept


def restore_newest_intact(make_manager: Callable[[], ocp.CheckpointManager], abstract_state, warn=None):
    """Resume from the newest checkpoint that restores: ``(manager, state, step)``, or
    ``(manager, None, None)`` when there is none.

    A newer checkpoint that cannot be restored (truncated files, a missing item folder) is
    named on stderr (``warn``) and moved, untouched, to ``RUN/checkpoints-damaged/<step>``:
    it is never deleted, and it no longer blocks the steps the resumed run saves again. When
    no checkpoint restores, a DareError names every damaged step and each is put back."""
    warn = warn or (lambda msg: print(f"dare-jax: {msg}", file=sys.stderr, flush=True))
    damaged = []  # (step, why, where it was moved)
    while True:
        # a fresh manager each try: orbax reads a run's item layout from the steps it lists,
        # so a damaged step left in place would also fail the intact ones
        mgr = make_manager()
        steps = mgr.all_steps()
        if not steps:
            break
        step = max(steps)
        try:
            state = mgr.restore(step, args=ocp.args.StandardRestore(placed(abstract_state)))
        except Exception as e:  # noqa: BLE001 - orbax raises many kinds on a damaged checkpoint
            root = Path(str(mgr.directory))
            dest, n = root.parent / DAMAGED_DIR / str(step), 1
            while dest.exists():  # an earlier damaged copy of the same step stays too
                dest, n = root.parent / DAMAGED_DIR / f"{step}.{n}", n + 1
            dest.parent.mkdir(parents=True, exist_ok=True)
            (root / str(step)).rename(dest)
            damaged.append((step, _why(e), root, dest))
            continue
        for s, why, root, dest in damaged:
            warn(f"checkpoint {root}/{s} is damaged ({why}); kept as {dest}")
        if damaged:
            warn(f"resuming from step {step}, the newest intact checkpoint")
        return mgr, state, step
    if not damaged:
        return mgr, None, None
    for s, _, root, dest in damaged:  # nothing to resume from: leave the run as it was
        dest.rename(root / str(s))
    with contextlib.suppress(OSError):
        (damaged[0][2].parent / DAMAGED_DIR).rmdir()
    raise DareError(f"no checkpoint in {damaged[0][2]} can be restored: "
                    + "; ".join(f"step {s} cannot be restored ({why})" for s, why, _, _ in damaged))


def best_step(mgr: ocp.CheckpointManager) -> int | None:
    best = None
    for s in mgr.all_steps():
        m = mgr.metrics(s) if hasattr(mgr, "metrics") else None
        if m and "val_loss" in m and (best is None or m["val_loss"] < best[1]):
            best = (s, m["val_loss"])
    return None if best is None else best[0]

