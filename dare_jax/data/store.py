"""Writing corpora: atomic files, the resumable ``CorpusWriter``, and ``merge_corpora``.

Every file is written to ``<name>.tmp`` and ``os.replace``-d into place, shard first, then
the manifest, so a killed producer leaves at worst a temp file or a shard the manifest does
not list; ``CorpusWriter.resume`` removes both and reports ``done_episodes`` so the producer
skips them. Because episodes carry their global index (derived from the command line, see
``data.reader.episode_range``), a rerun with the same arguments produces exactly the
missing episodes.
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import os
import socket
from pathlib import Path

import numpy as np

from dare_jax.core.config import EnvConfig
from dare_jax.core.errors import DareError
from dare_jax.data.episodes import as_int, normalize_episode, pack_shard
from dare_jax.data.manifest import (
    MANIFEST,
    SHARD_RE,
    TMP_SUFFIX,
    as_paths,
    check_config,
    first_difference,
    json_normal,
    load_manifest,
    load_many,
    new_manifest,
    now,
    read_verified,
    shard_ids,
    versions,
)


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:  # pragma: no cover - not possible on every platform
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


LOCK_FILE = ".writer.lock"


class FolderLock:
    """An exclusive lock on a folder (``fcntl.flock`` on ``FOLDER/.writer.lock``), held by one
    writer at a time and dropped when it closes or its process dies (no stale locks). The
    file names the holder (pid, host, time), which a refused second writer is told; it is
    removed on release, so a finished folder holds only its own files."""

    def __init__(self, folder: Path, what: str):
        self.path = Path(folder) / LOCK_FILE
        self._fd: int | None = None
        while self._fd is None:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 4096, 0).decode(errors="replace").strip() or "another process"
                os.close(fd)
                raise DareError(f"{what} {folder} is being written by {holder}; wait for it to finish "
                                f"or write to another folder") from None
            try:  # the holder before us may have removed the file between our open and our lock
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self._fd = fd
            else:
                os.close(fd)
        os.ftruncate(self._fd, 0)
        os.pwrite(self._fd, f"pid {os.getpid()} on {socket.gethostname()} (since {now()})".encode(), 0)

    def release(self) -> None:
        if self._fd is not None:
            self.path.unlink(missing_ok=True)  # while still held (see the check in __init__)
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    __del__ = release


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via ``path.tmp`` + fsync + ``os.replace``."""
    tmp = path.with_name(path.name + TMP_SUFFIX)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)



class CorpusWriter:
    """Buffer episodes and write them as shards of ``shard_episodes`` episodes.

    ``CorpusWriter(out_dir, cfg, meta)`` starts a new corpus (``out_dir`` must not hold one);
    ``CorpusWriter(out_dir, cfg, meta, resume=True)`` (= ``CorpusWriter.resume``) continues
    the corpus there (or starts one if there is none): cfg and meta must equal the stored
    ones, stray temp files and shards the manifest does not list are removed (``removed``),
    and ``done_episodes`` says which global indices to skip. Use as a context manager, or
    call ``close()``: the last, partial shard is written then.
    """

    def __init__(self, out_dir, cfg: EnvConfig, meta: dict, shard_episodes: int = 64, *,
                 resume: bool = False):
        self.out_dir = Path(out_dir)
        self.cfg = cfg
        self.meta = json_normal(meta, "corpus meta")
        if not isinstance(self.meta, dict):
            raise DareError(f"corpus meta must be a dict, got {type(meta).__name__}")
        if shard_episodes < 1:
            raise DareError(f"shard_episodes must be >= 1, got {shard_episodes}")
        self.shard_episodes = int(shard_episodes)
        self._pending: list[dict] = []
        self._pending_failed: list[dict] = []
        self._pending_ids: set[int] = set()
        self._closed = False
        mpath = self.out_dir / MANIFEST
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise DareError(f"corpus {self.out_dir}: exists and is not a directory")
        # one writer per corpus folder: a second one would redo the work and remove the
        # shards the first has written but not listed yet
        existed = self.out_dir.is_dir()
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self._lock = FolderLock(self.out_dir, "corpus")
        try:
            self._open(mpath, resume)
        except BaseException:
            self._lock.release()
            if not existed and not any(self.out_dir.iterdir()):
                self.out_dir.rmdir()
            raise

    def _open(self, mpath: Path, resume: bool) -> None:
        cfg = self.cfg
        if mpath.exists():
            if not resume:
                raise DareError(f"corpus {self.out_dir} already exists; resume it (resume=True) "
                                f"or choose another directory")
            m = load_manifest(self.out_dir)
            check_config(m["config"], cfg, f"corpus {self.out_dir}")
            d = first_difference(m["meta"], self.meta, "meta")
            if d:
                raise DareError(f"corpus {self.out_dir}: {d[0]} is {d[1]!r} in the corpus but "
                                f"{d[2]!r} in this run; resume with the same arguments")
            for s in m["shards"]:
                f = self.out_dir / s["file"]
                if not f.is_file() or f.stat().st_size != s["bytes"]:
                    raise DareError(f"corpus {self.out_dir}: shard {f} listed in the manifest is "
                                    f"missing or has the wrong size; remove the corpus or the shard's "
                                    f"entry by hand")
            self._manifest = m
        else:
            if not resume and self.out_dir.is_dir() and self._strays(set()):
                raise DareError(f"corpus {self.out_dir} holds shard or temp files but no {MANIFEST}; "
                                f"resume (resume=True) to discard them, or choose another directory")
            self._manifest = new_manifest(cfg, self.meta)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        listed = {s["file"] for s in self._manifest["shards"]}
        self.removed: list[Path] = []
        for f in self._strays(listed):
            f.unlink()
            self.removed.append(f)
        if not mpath.exists():
            self._write_manifest()
        self._stored = {int(e["index"]) for e in self._manifest["episodes"]}
        self._failed = {int(e["index"]) for e in self._manifest["failed"]}
        ids = shard_ids(self._manifest)
        self._next_shard = max(ids) + 1 if ids else 0

    @classmethod
    def resume(cls, out_dir, cfg: EnvConfig, meta: dict, shard_episodes: int = 64) -> "CorpusWriter":
        return cls(out_dir, cfg, meta, shard_episodes, resume=True)

    # -- state
    @property
    def done_episodes(self) -> set[int]:
        """Global indices stored or reported failed (including this writer's buffer): skip these."""
        return self._stored | self._failed | self._pending_ids

    @property
    def stored_episodes(self) -> set[int]:
        return set(self._stored)

    @property
    def failed_episodes(self) -> set[int]:
        return set(self._failed)

    @property
    def manifest(self) -> dict:
        return self._manifest

    def _strays(self, listed: set[str]) -> list[Path]:
        out = []
        for f in sorted(self.out_dir.iterdir()):
            if not f.is_file():
                continue
            name = f.name
            if name.endswith(TMP_SUFFIX) and (name.startswith("shard-") or name.startswith(MANIFEST)):
                out.append(f)
            elif SHARD_RE.match(name) and name not in listed:
                out.append(f)
        return out

    def _check_new(self, index: int) -> None:
        if self._closed:
            raise DareError(f"corpus {self.out_dir}: the writer is closed")
        if index in self._stored or index in self._failed or index in self._pending_ids:
            raise DareError(f"corpus {self.out_dir}: episode {index} is already stored or recorded "
                            f"as failed (skip writer.done_episodes)")

    # -- adding
    def add(self, episode: dict) -> None:
        """Validate and buffer one episode; writes a shard when the buffer is full."""
        ep = normalize_episode(episode, self.cfg)
        self._check_new(ep["index"])
        self._pending.append(ep)
        self._pending_ids.add(ep["index"])
        if len(self._pending) >= self.shard_episodes:
            self.flush()

    def add_failed(self, index: int, map: str, steps: int, distance: float, seed: int | None = None,
                   reason: str | None = None) -> None:
        """Record an episode the producer did not finish (it is counted, not stored)."""
        index = as_int(index, "failed episode index")
        self._check_new(index)
        entry = {"index": index, "map": str(map), "steps": int(steps), "distance_m": float(distance),
                 "seed": None if seed is None else int(seed)}
        if reason is not None:
            entry["reason"] = str(reason)
        self._pending_failed.append(entry)
        self._pending_ids.add(index)

    # -- writing
    def flush(self) -> None:
        """Write the buffered episodes as a shard (if any) and the manifest."""
        if self._pending:
            self._write_shard(self._pending)
            self._stored |= {e["index"] for e in self._pending}
            self._pending = []
        if self._pending_failed:
            self._manifest["failed"].extend(self._pending_failed)
            self._failed |= {e["index"] for e in self._pending_failed}
            self._pending_failed = []
        self._pending_ids = set()
        self._write_manifest()

    def close(self) -> None:
        if not self._closed:
            try:
                self.flush()
            finally:
                self._closed = True
                self._lock.release()

    def __enter__(self) -> "CorpusWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _write_shard(self, eps: list[dict]) -> None:
        name = f"shard-{self._next_shard:06d}.npz"
        arrays = pack_shard(eps, self.cfg)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        data = buf.getvalue()
        atomic_write(self.out_dir / name, data)
        self._next_shard += 1
        hist = np.bincount(arrays["action"].astype(np.int64), minlength=self.cfg.n_neighbours)
        pos = len(self._manifest["shards"])
        self._manifest["shards"].append({
            "file": name, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data),
            "episodes": len(eps), "steps": int(arrays["episode_steps"].sum()),
            "action_hist": hist.tolist(), "written": {"time": now(), **versions()}})
        for e, off in zip(eps, arrays["episode_offset"].tolist()):
            self._manifest["episodes"].append({
                "index": e["index"], "map": e["map"], "seed": e["seed"], "start": e["start"].tolist(),
                "steps": e["steps"], "distance_m": e["distance_m"], "success": e["success"],
                "shard": pos, "offset": off})

    def _write_manifest(self) -> None:
        m = self._manifest
        m["totals"] = {"shards": len(m["shards"]), "episodes": len(m["episodes"]),
                       "steps": int(sum(e["steps"] for e in m["episodes"])), "failed": len(m["failed"])}
        m["updated"] = now()
        atomic_write(self.out_dir / MANIFEST, json.dumps(m, indent=1).encode())



def merge_corpora(dirs, out, cfg: EnvConfig | None = None) -> Path:
    """Copy several corpora (same config, disjoint episode indices) into one new corpus.

    Shards are checksum-verified and renumbered; the meta is kept when all corpora agree,
    else it becomes ``{"merged": [meta, ...]}``.
    """
    paths = as_paths(dirs)
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DareError(f"merge target {out} exists and is not an empty directory")
    manifests, cfg = load_many(paths, cfg)
    metas = [m["meta"] for m in manifests]
    meta = metas[0] if all(first_difference(metas[0], x, "meta") is None for x in metas) \
        else {"merged": [{"corpus": str(p), "meta": x} for p, x in zip(paths, metas)]}
    merged = new_manifest(cfg, meta)
    merged["merged_from"] = [str(p) for p in paths]
    out.mkdir(parents=True, exist_ok=True)
    for p, m in zip(paths, manifests):
        base = len(merged["shards"])
        for s in m["shards"]:
            data = read_verified(p, s, skip=False)
            name = f"shard-{len(merged['shards']):06d}.npz"
            atomic_write(out / name, data)
            merged["shards"].append({**s, "file": name, "merged_from": f"{p}/{s['file']}"})
        merged["episodes"].extend({**e, "shard": e["shard"] + base} for e in m["episodes"])
        merged["failed"].extend(m["failed"])
    merged["episodes"].sort(key=lambda e: (e["shard"], e["offset"]))
    merged["totals"] = {"shards": len(merged["shards"]), "episodes": len(merged["episodes"]),
                        "steps": int(sum(e["steps"] for e in merged["episodes"])),
                        "failed": len(merged["failed"])}
    atomic_write(out / MANIFEST, json.dumps(merged, indent=1).encode())
    return out

