"""The environment of a worker process that runs XLA on one CPU thread (``demos --workers``,
``bench expert --workers``): several such processes side by side keep a machine's cores
busier than one process, whose small per-episode ops leave its thread pool mostly idle."""

from __future__ import annotations

import os

ONE_THREAD_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def one_xla_thread_env(env: dict | None = None) -> dict:
    """A copy of ``env`` (default: this process's) with XLA limited to one thread."""
    out = dict(os.environ if env is None else env)
    out["XLA_FLAGS"] = (out.get("XLA_FLAGS", "") + " " + ONE_THREAD_XLA_FLAGS).strip()
    return out


def available_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1
