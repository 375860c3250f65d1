"""Exported DARE weights: one ``.npz`` of named float32 arrays plus a JSON manifest (NumPy only).

Layout: every parameter under its Flax path joined by "/" (``encoder/layer0/attn/query/kernel``),
and ``__manifest__``: the UTF-8 JSON manifest as a uint8 array::

    format          "dare_jax.weights"
    version         FORMAT_VERSION
    model           ModelConfig fields
    graph           the EnvConfig the policy was trained on (cell size, node resolution, ...)
    schedule        {"kind": "squaredcos_cap_v2", "steps": K, "alphas_cumprod": [...], "ddim_steps",
                    and the planners' defaults "votes", "temperature", "hot_after", "pick"}
    actions         how the 10 values decode to a hop (``core.actions.action_decoding``)
    checksum        sha256 over the arrays (name, dtype, shape, bytes; names sorted)
    meta            free-form: run, step, samples seen, validation loss, ...

``read_weights`` refuses a file whose format, version or checksum does not match.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from pathlib import Path

import numpy as np

from dare_jax.core.actions import action_decoding

FORMAT = "dare_jax.weights"
FORMAT_VERSION = 1
MANIFEST_KEY = "__manifest__"
# the manifest's model["kind"] of an ARiADNE policy file (a DARE file's model has no kind)
ARIADNE_KIND = "ariadne"


def is_ariadne_file(manifest: dict) -> bool:
    """Whether a weight file's manifest is an ARiADNE policy's (``export-rl``), not DARE's."""
    return isinstance(manifest.get("model"), dict) and manifest["model"].get("kind") == ARIADNE_KIND


class WeightsError(ValueError):
    """An exported weight file that cannot be used (wrong format, version or checksum)."""


class SamplerError(ValueError):
    """A sampler setting (votes, temperature, hot_after, pick) out of range."""


# how a planner picks the hop it executes among its ``votes`` samples: the hop most samples
# choose, the sample's hop that the model's hop head (``ModelConfig.hop_loss``) scores highest,
# or the head's choice that gives way to the majority on a node stood on ``hot_after`` times or
# more (an escape from the loops the head's own favourite hop can drive)
PICKS = ("majority", "head", "head-escape")
HEAD_PICKS = ("head", "head-escape")  # the picks that read the hop head (a file needs one)


def sampler_settings(schedule: dict | None, votes=None, temperature=None, hot_after=None,
                     pick=None) -> tuple[int, float, int, str]:
    """The planners' sampler settings (votes, temperature, hot_after, pick): each value given,
    else the weight file's ``schedule`` default (1, 1.0, 0 and "majority" for files written
    before it and for none), checked; ``SamplerError`` names a bad one. Shared by the JAX and
    onboard planners."""
    schedule = schedule or {}
    pick = schedule.get("pick", "majority") if pick is None else pick
    if pick not in PICKS:
        raise SamplerError(f"pick must be one of {', '.join(PICKS)}, got {pick!r}")
    votes = schedule.get("votes", 1) if votes is None else votes
    temperature = schedule.get("temperature", 1.0) if temperature is None else temperature
    hot_after = schedule.get("hot_after", 0) if hot_after is None else hot_after
    if int(votes) < 1:
        raise SamplerError(f"votes must be >= 1, got {votes}")
    try:
        t = float(temperature)
    except (TypeError, ValueError):
        raise SamplerError(f"temperature must be a number >= 0, got {temperature!r}") from None
    if not (np.isfinite(t) and t >= 0):
        raise SamplerError(f"temperature must be a finite number >= 0 (the scale of DDIM's initial noise), got {t}")
    if int(hot_after) < 0:
        raise SamplerError(f"hot_after must be >= 0 (0: never), got {hot_after}")
    if pick == "head-escape" and int(hot_after) < 1:
        raise SamplerError("pick head-escape gives way to the majority from a node's hot_after-th visit, "
                           f"so it needs hot_after >= 1, got {hot_after}")
    return int(votes), t, int(hot_after), str(pick)


def ordinal(n: int) -> str:
    """1st, 2nd, 3rd, 4th, ..., 11th, 12th, 13th, 21st (the hot-after visit in descriptions)."""
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def write_weights(path, arrays: dict[str, np.ndarray], model: dict, graph: dict, schedule: dict,
                  meta: dict | None = None) -> Path:
    """Write arrays + manifest atomically (temp file, then rename)."""
    path = Path(path)
    arrays = {k: np.asarray(v, np.float32) for k, v in arrays.items()}
    if MANIFEST_KEY in arrays:
        raise WeightsError(f"parameter name {MANIFEST_KEY!r} is reserved")
    manifest = {"format": FORMAT, "version": FORMAT_VERSION, "model": model, "graph": graph,
                "schedule": schedule, "actions": action_decoding(int(graph.get("neighbour_radius", 2))),
                "checksum": checksum(arrays), "meta": meta or {}}
    buf = io.BytesIO()
    np.savez(buf, **arrays, **{MANIFEST_KEY: np.frombuffer(json.dumps(manifest).encode(), np.uint8)})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(buf.getvalue())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def read_weights(path) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, manifest) of an exported file, verified."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"weights file {path} does not exist")
    if not zipfile.is_zipfile(path):  # else NumPy's error speaks of pickled data
        raise WeightsError(f"{path} is not a readable .npz weight file (not a whole zip archive)")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001 - any decoding failure means an unusable file
        raise WeightsError(f"{path} is not a readable .npz weight file ({type(e).__name__}: {e})") from None
    if MANIFEST_KEY not in data:
        raise WeightsError(f"{path} has no {MANIFEST_KEY}: not a dare-jax weight file")
    try:
        manifest = json.loads(data.pop(MANIFEST_KEY).tobytes().decode())
    except Exception as e:  # noqa: BLE001
        raise WeightsError(f"{path}: the manifest is not valid JSON ({e})") from None
    if manifest.get("format") != FORMAT:
        raise WeightsError(f"{path}: format {manifest.get('format')!r}, expected {FORMAT!r}")
    if manifest.get("version") != FORMAT_VERSION:
        raise WeightsError(f"{path}: format version {manifest.get('version')}, this reader knows {FORMAT_VERSION}")
    for key in ("model", "graph", "schedule", "checksum"):
        if key not in manifest:
            raise WeightsError(f"{path}: the manifest lacks {key!r}")
    if checksum(data) != manifest["checksum"]:
        raise WeightsError(f"{path}: checksum mismatch: the arrays are not the ones the manifest was written for")
    return data, manifest


def unflatten(arrays: dict[str, np.ndarray]) -> dict:
    """{"a/b/c": x} -> {"a": {"b": {"c": x}}}."""
    tree: dict = {}
    for name, a in arrays.items():
        node = tree
        *parents, leaf = name.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = a
    return tree


def flatten(tree, prefix: str = "") -> dict[str, np.ndarray]:
    out = {}
    for k, v in tree.items():
        name = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, dict):
            out.update(flatten(v, name))
        else:
            out[name] = np.asarray(v)
    return out
