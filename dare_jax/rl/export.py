"""ARiADNE weight files: the policy of a ``train-rl`` run as NumPy arrays, with a model card.

The same container as DARE's (``dare_jax.core.weights``: arrays + JSON manifest with a
checksum); the manifest's ``model`` is ``{"kind": "ariadne", "rl": RLConfig}`` and its
``schedule`` ``{"kind": "none"}`` (no diffusion), so DARE's loaders refuse it by name.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dare_jax.core.config import EnvConfig
from dare_jax.core.errors import DareError
from dare_jax.core.weights import (
    ARIADNE_KIND,
    WeightsError,
    flatten,
    is_ariadne_file,
    read_weights,
    unflatten,
    write_weights,
)
from dare_jax.rl.config import RLConfig



def _to_dict(tree):
    return {k: _to_dict(v) for k, v in tree.items()} if hasattr(tree, "items") else tree


def export_policy(run: Path, out: Path) -> tuple[Path, dict]:
    """Write the latest policy of ``run`` to ``out``; returns (path, meta)."""
    from dare_jax.rl.loop import load_policy, read_run_config

    rc, env_cfg, params, info = load_policy(Path(run))
    _, _, raw = read_run_config(Path(run))
    meta = {"run": str(run), "iterations": info["step"], "preset": raw.get("preset"), "maps": raw.get("maps"),
            "seed": raw.get("seed"), "env_steps": info["env_steps"], "updates": info["updates"]}
    arrays = flatten(jax.tree_util.tree_map(lambda x: np.asarray(x, np.float32), _to_dict(params)))
    path = write_weights(out, arrays, {"kind": ARIADNE_KIND, "rl": rc.to_dict()}, env_cfg.to_dict(), {"kind": "none"}, meta)
    return path, meta


def load_policy_file(path, cfg: EnvConfig | None = None) -> tuple[RLConfig, dict, dict]:
    """(RLConfig, policy params, manifest) of an exported ARiADNE ``.npz``."""
    from dare_jax.model.export import check_graph

    try:
        arrays, manifest = read_weights(path)
    except WeightsError as e:
        raise DareError(str(e)) from None
    if not is_ariadne_file(manifest):
        raise DareError(f"{path} is not an ARiADNE weight file (a DARE file? use planner 'dare')")
    rc = RLConfig.from_dict(manifest["model"]["rl"])
    check_graph(manifest["graph"], cfg, str(path))
    return rc, jax.tree_util.tree_map(jnp.asarray, unflatten(arrays)), manifest


def _records(run) -> list[dict]:
    f = Path(run) / "metrics.jsonl"
    return [json.loads(x) for x in f.read_text().splitlines() if x.strip()] if f.is_file() else []


def _finite(records: list[dict], key: str) -> list[float]:
    return [float(r[key]) for r in records if r.get(key) is not None and np.isfinite(float(r[key]))]


def _median(records: list[dict], key: str) -> float:
    v = _finite(records, key)
    return float(np.median(v)) if v else float("nan")


def _overrides(raw: dict) -> str:
    """`` --set F=V ...`` for the RL fields where the run differs from its preset ('' if none)."""
    from dare_jax.rl.config import PRESETS

    preset = PRESETS.get(raw.get("preset"))
    if preset is None:
        return ""
    base = preset.to_dict()
    diff = [f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in raw["rl"].items() if base.get(k) != v]
    return (" --set " + " ".join(diff)) if diff else ""


def write_card(path: Path, run: Path, weights: Path, meta: dict, eval_results: Path | None = None) -> Path:
    """The model card beside an exported ARiADNE file."""
    from dare_jax.runs.card import _cpu, evaluation_section, training_time

    raw = json.loads((Path(run) / "config.json").read_text())
    rc = raw["rl"]
    # one record per logged iteration up to the exported one (a resumed session logs again
    # the iterations after its last checkpoint: the later record wins)
    by_step = {int(r["step"]): r for r in _records(run) if r.get("kind") == "train"}
    train = [by_step[k] for k in sorted(by_step) if k <= meta["iterations"]]
    t = training_time(run)
    n_ep = sum(int(r.get("episodes") or 0) for r in train)
    tail = train[-max(1, len(train) // 10):]

    def mean(key):
        v = _finite(tail, key)
        return float(np.mean(v)) if v else float("nan")

    sets = _overrides(raw)
    n_skip = int(raw.get("skip_maps", 0))
    skip = f", after the first {n_skip} in string order" if n_skip else ""
    skip_flag = f" --skip-maps {n_skip}" if n_skip else ""
    lines = [
        f"# ARiADNE weights: `{weights.name}`", "",
        f"Exported from `{run}` at iteration {meta['iterations']} (the SAC policy; greedy at test time).", "",
        "| | |", "|---|---|",
        f"| config | `{raw.get('preset')}` preset: d {rc['d_model']} encoder x {rc['enc_layers']} layers, "
        f"{rc['n_envs']} environments x {rc['collect_steps']} hops, {rc['updates']} update(s) per iteration, "
        f"batch {rc['batch_size']}, replay {rc['replay_size']}, lr {rc['lr']} |",
        f"| training maps | {raw.get('maps')}{skip} ({rc['map_cells']} x {rc['map_cells']} cells, cap {rc['max_steps']} hops) |",
        f"| iterations | {meta['iterations']} |",
        f"| environment steps | {meta.get('env_steps')} ({n_ep} episodes ended) |",
        f"| SAC updates | {meta.get('updates')} |",
        f"| throughput | {_median(train, 'env_steps_per_s'):.1f} environment steps/s with the updates "
        f"(median of the logged windows) |",
        f"| hardware | {jax.devices()[0].device_kind}: {_cpu()}, {os.cpu_count()} cores |",
        f"| wall time | {t['wall_s'] / 3600:.2f} h over {t['sessions']} session(s) |",
        f"| last tenth of training | success {mean('success_rate'):.0%}, return {mean('episode_return'):.2f}, "
        f"distance {mean('episode_distance_m'):.1f} m per finished episode, log alpha {mean('log_alpha'):.2f} |",
        "", "## Reproduce", "", "```bash",
        f"dare-jax train-rl --out {run} --config {raw.get('preset')} --steps {meta['iterations']} "
        f"--seed {raw.get('seed')} --maps {raw.get('maps')}{skip_flag}{sets}  # add --resume after a stop",
        f"dare-jax export-rl {run} --out {weights}", "```", ""]
    lines += evaluation_section(eval_results)
    path.write_text("\n".join(lines))
    return path
