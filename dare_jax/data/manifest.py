"""The corpus on disk: format, manifest and shard checksums.

A corpus is a directory (``out_dir``)::

    manifest.json        format version, EnvConfig, producer meta, library versions, the
                         shard list (file, sha256, bytes, episodes, steps, action histogram),
                         every stored episode (index, map, seed, start, steps, distance_m,
                         success, shard, offset) and every failed episode the producer
                         reported (index, map, steps, distance_m, seed)
    shard-000000.npz     np.savez_compressed: per-step arrays of the shard's episodes
    shard-000001.npz     concatenated (``data.episodes``: the layout of a shard), plus
    ...                  per-episode arrays

Every file is written to ``<name>.tmp`` and ``os.replace``-d into place, shard first, then
the manifest (``data.store``). Several corpora read together (``load_many``) must share
their config and hold disjoint episode indices.
"""

from __future__ import annotations

import datetime
import hashlib
import importlib.metadata
import json
import os
import platform
import re
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from dare_jax.core.config import EnvConfig
from dare_jax.core.errors import DareError

FORMAT = "dare_jax.corpus"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
# a demos corpus whose meta has no "batch" was made at this batch size (the default then)
DEMOS_LEGACY_BATCH = 16
TMP_SUFFIX = ".tmp"
SHARD_RE = re.compile(r"^shard-(\d{6,})\.npz$")


def versions() -> dict:
    try:
        dj = importlib.metadata.version("dare-jax")
    except importlib.metadata.PackageNotFoundError:  # pragma: no cover
        dj = "unknown"
    return {"numpy": np.__version__, "dare_jax": dj, "python": platform.python_version()}


def now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def json_normal(obj, what: str):
    try:
        return json.loads(json.dumps(obj, sort_keys=True))
    except (TypeError, ValueError) as e:
        raise DareError(f"{what} must be JSON-serialisable: {e}") from None


def first_difference(a, b, path: str):
    """Path and values of the first difference between two JSON values, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if key not in a:
                return f"{path}.{key}", "<missing>", b[key]
            if key not in b:
                return f"{path}.{key}", a[key], "<missing>"
            d = first_difference(a[key], b[key], f"{path}.{key}")
            if d:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            d = first_difference(x, y, f"{path}[{i}]")
            if d:
                return d
        return None
    if a != b or type(a) is not type(b) and not (isinstance(a, (int, float)) and isinstance(b, (int, float))):
        return path, a, b
    return None


def as_paths(paths) -> list[Path]:
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    out = [Path(p) for p in paths]
    if not out:
        raise DareError("no corpus directory given")
    if len({p.resolve() for p in out}) != len(out):
        raise DareError(f"the same corpus directory is given twice: {[str(p) for p in out]}")
    return out


def new_manifest(cfg: EnvConfig, meta: dict) -> dict:
    return {"format": FORMAT, "version": FORMAT_VERSION, "created": now(), "config": cfg.to_dict(),
            "meta": meta, "versions": versions(), "shards": [], "episodes": [], "failed": [],
            "totals": {"shards": 0, "episodes": 0, "steps": 0, "failed": 0}}


def part_metas(meta: dict) -> list[dict]:
    """A manifest meta's producer metas: itself, or for a merged corpus (``demos --workers``,
    ``merge_corpora``: ``{"merged": [{"corpus": PATH, "meta": META}, ...]}``) its parts'
    metas, recursively, in order."""
    if "merged" not in meta:
        return [meta]
    return [m for part in meta["merged"] for m in part_metas(part.get("meta", {}))]


def load_manifest(path: Path) -> dict:
    if not path.is_dir():
        raise DareError(f"corpus {path}: no such directory")
    mpath = path / MANIFEST
    if not mpath.is_file():
        raise DareError(f"corpus {path}: no {MANIFEST} (not a corpus, or its producer never started)")
    try:
        m = json.loads(mpath.read_text())
    except (OSError, ValueError) as e:
        raise DareError(f"corpus {path}: {MANIFEST} is unreadable ({e})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise DareError(f"corpus {path}: {MANIFEST} is not a dare_jax corpus manifest")
    if m.get("version") != FORMAT_VERSION:
        raise DareError(f"corpus {path}: format version {m.get('version')!r}; this dare_jax reads "
                        f"version {FORMAT_VERSION}")
    for key in ("config", "meta", "shards", "episodes", "failed"):
        if key not in m:
            raise DareError(f"corpus {path}: {MANIFEST} has no field {key!r}")
    return m


def check_config(have: dict, cfg: EnvConfig, where: str) -> None:
    want = cfg.to_dict()
    for key in sorted(set(want) | set(have)):
        if key not in have:
            raise DareError(f"{where}: config field {key} is missing from the corpus "
                            f"(expected {want[key]!r})")
        if key not in want:
            raise DareError(f"{where}: config field {key}={have[key]!r} of the corpus is unknown "
                            f"to this EnvConfig")
        if have[key] != want[key]:
            raise DareError(f"{where}: config field {key} is {have[key]!r} in the corpus but "
                            f"{want[key]!r} in the given EnvConfig")


def config_of(m: dict, where: str) -> EnvConfig:
    try:
        return EnvConfig(**m["config"])
    except (TypeError, ValueError) as e:
        raise DareError(f"{where}: config in {MANIFEST} is not a valid EnvConfig ({e})") from None


def check_disjoint(paths: Sequence[Path], manifests: Sequence[dict]) -> None:
    owner: dict[int, Path] = {}
    for p, m in zip(paths, manifests):
        for e in list(m["episodes"]) + list(m["failed"]):
            i = int(e["index"])
            if i in owner:
                where = "twice in corpus " + str(p) if owner[i] == p else f"in both {owner[i]} and {p}"
                raise DareError(f"episode index {i} appears {where}: the corpora overlap "
                                f"(use disjoint --shard i/n ranges)")
            owner[i] = p


def load_many(paths: Sequence[Path], cfg: EnvConfig | None) -> tuple[list[dict], EnvConfig]:
    manifests = [load_manifest(p) for p in paths]
    if cfg is None:
        cfg = config_of(manifests[0], f"corpus {paths[0]}")
    for p, m in zip(paths, manifests):
        check_config(m["config"], cfg, f"corpus {p}")
    check_disjoint(paths, manifests)
    return manifests, cfg



def shard_ids(m: dict) -> list[int]:
    return [int(SHARD_RE.match(s["file"]).group(1)) for s in m["shards"]]


def read_verified(corpus: Path, entry: dict, skip: bool) -> bytes | None:
    """Bytes of a shard whose size and sha256 match the manifest, else DareError / warning."""
    path = corpus / entry["file"]
    try:
        data = path.read_bytes()
    except OSError as e:
        msg = f"shard {path} cannot be read ({e.strerror or e})"
    else:
        digest = hashlib.sha256(data).hexdigest()
        if len(data) == entry["bytes"] and digest == entry["sha256"]:
            return data
        msg = (f"shard {path} is corrupt or truncated: {len(data)} bytes, sha256 {digest[:16]}..., "
               f"the manifest records {entry['bytes']} bytes, sha256 {entry['sha256'][:16]}...")
    if skip:
        warnings.warn(msg + "; skipping it", RuntimeWarning, stacklevel=3)
        return None
    raise DareError(msg)

