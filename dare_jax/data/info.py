"""``corpus_info``: counts and statistics of corpora, from their manifests (and, to verify
them, their shards' checksums)."""

from __future__ import annotations

import warnings

import numpy as np

from dare_jax.core.config import EnvConfig
from dare_jax.data.manifest import MANIFEST, as_paths, load_many, read_verified
from dare_jax.data.reader import HORIZON, OBS_STEPS


def corpus_info(paths, cfg: EnvConfig | None = None, verify: bool = False) -> dict:
    """Summary of one or several corpora, from their manifests: no shard is opened, but a
    shard file that is not there is listed (``missing_shards``). ``verify``: also read every
    shard and check its size and sha256 against the manifest (``corrupt_shards``)."""
    paths = as_paths(paths)
    manifests, cfg = load_many(paths, cfg)
    eps = [e for m in manifests for e in m["episodes"]]
    failed = [f for m in manifests for f in m["failed"]]
    steps = np.array([e["steps"] for e in eps], np.int64)
    dist = np.array([e["distance_m"] for e in eps], np.float64)
    hist = np.zeros(cfg.n_neighbours, np.int64)
    shard_bytes, missing, corrupt = 0, [], []
    for p, m in zip(paths, manifests):
        for s in m["shards"]:
            hist += np.array(s["action_hist"], np.int64)
            f = p / s["file"]
            if not f.is_file():
                missing.append(str(f))
                continue
            shard_bytes += f.stat().st_size
            if verify:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    if read_verified(p, s, skip=True) is None:
                        corrupt.append(str(f))
    manifest_bytes = sum((p / MANIFEST).stat().st_size for p in paths)
    total = shard_bytes + manifest_bytes
    n_steps = int(steps.sum())
    return {
        "corpora": [str(p) for p in paths],
        "config": cfg.to_dict(),
        "meta": [m["meta"] for m in manifests],
        "shards": sum(len(m["shards"]) for m in manifests),
        "episodes": len(eps),
        "steps": n_steps,
        "samples": n_steps,  # pad_end=True: one sample per step
        "samples_no_pad_end": int(np.maximum(steps - (HORIZON - OBS_STEPS), 0).sum()),
        "steps_mean": float(steps.mean()) if len(eps) else None,
        "distance_mean": float(dist.mean()) if len(eps) else None,
        "distance_std": float(dist.std()) if len(eps) else None,  # population std (ddof=0)
        "success_rate": float(np.mean([e["success"] for e in eps])) if len(eps) else None,
        "failed_dropped": len(failed),
        "action_hist": hist.tolist(),
        "bytes": total,
        "shard_bytes": shard_bytes,
        "bytes_per_step": total / n_steps if n_steps else None,
        "missing_shards": missing,
        **({"corrupt_shards": corrupt} if verify else {}),
    }

