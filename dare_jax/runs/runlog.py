"""A run's log: ``RUN/metrics.jsonl`` (one JSON object a record) and TensorBoard scalars.

Shared by ``dare-jax train`` and ``dare-jax train-rl``. Non-finite numbers are written as
``null`` (JSON has no NaN).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np

from dare_jax.core.jsonsafe import finite_or_none


class RunLog:
    """Process 0 of a multi-process run writes the log; the others' writes are no-ops."""

    def __init__(self, run: Path):
        from dare_jax.runs.runtime import is_primary

        self.run = run
        self._f = self._tb = None
        if not is_primary():
            return
        self._f = open(run / "metrics.jsonl", "a")
        try:
            from tensorboardX import SummaryWriter

            self._tb = SummaryWriter(str(run / "tb"))
        except ImportError:  # pragma: no cover - tensorboardX is a declared dependency
            self._tb = None

    def write(self, kind: str, step: int, values: dict) -> None:
        def num(v):
            return finite_or_none(float(v) if isinstance(v, (int, np.ndarray, jax.Array)) else v)

        if self._f is None:
            return
        rec = {"kind": kind, "step": int(step), "time": round(time.time(), 3), **{k: num(v) for k, v in values.items()}}
        self._f.write(json.dumps(rec) + "\n")
        self._f.flush()
        if self._tb is not None:
            for k, v in values.items():
                if (isinstance(v, (int, float, np.floating)) or (hasattr(v, "shape") and np.ndim(v) == 0)) \
                        and np.isfinite(float(v)):
                    self._tb.add_scalar(f"{kind}/{k}", float(v), int(step))

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
        if self._tb is not None:
            self._tb.close()
