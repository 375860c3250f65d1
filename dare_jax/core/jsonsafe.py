"""JSON has no NaN or infinity: what dare-jax writes as JSON holds ``null`` there instead.

Standard library only (the command modules import it before NumPy may load)."""

from __future__ import annotations

import math


def finite_or_none(obj):
    """``obj`` with every non-finite number (NaN, inf) replaced by None, in nested dicts,
    lists and tuples too; NumPy scalars become Python floats. ``json.dumps`` of the result
    is real JSON."""
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, bool) or isinstance(obj, int) and not hasattr(obj, "dtype"):
        return obj
    if hasattr(obj, "dtype") and getattr(obj, "ndim", None) == 0 and obj.dtype.kind in "iub":
        return obj.item()
    if isinstance(obj, float) or (hasattr(obj, "dtype") and getattr(obj, "ndim", None) == 0):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj
