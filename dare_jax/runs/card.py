"""The model card written beside exported weights: what the weights are and how to remake them."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

from dare_jax.core.errors import DareError
from dare_jax.core.model_config import THIN_ENCODER_FEATURES, student_layers
from dare_jax.core.weights import HEAD_PICKS, ordinal
from dare_jax.data.info import corpus_info
from dare_jax.data.manifest import DEMOS_LEGACY_BATCH, part_metas
from dare_jax.maps.sources import shown_maps


def training_time(run: Path, gap_s: float = 600.0) -> dict:
    """Wall time from the run's log: the sum of intervals between records shorter than
    ``gap_s`` (a stop and a later resume leave a gap that is not counted), and sessions."""
    f = Path(run) / "metrics.jsonl"
    recs = [json.loads(x) for x in f.read_text().splitlines() if x.strip()] if f.is_file() else []
    times = sorted(r["time"] for r in recs)
    total, sessions = 0.0, 1 if times else 0
    for a, b in zip(times, times[1:]):
        if b - a < gap_s:
            total += b - a
        else:
            sessions += 1
    return {"wall_s": round(total, 1), "sessions": sessions}


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _changed(cfg: dict) -> str:
    """The train flags that remake a run's config from its preset (``--steps``, ``--set``);
    a distillation's model is its teacher's and its steps are flags of their own."""
    from dare_jax.core.model_config import preset

    mc, tc = preset(cfg["preset"])
    if cfg.get("teacher"):
        want = {k: v for k, v in tc.to_dict().items() if k not in ("teacher_steps",)}
        if cfg["model"]["enc_layers"] < cfg["teacher"]["model"]["enc_layers"]:
            want["distill_features"] = THIN_ENCODER_FEATURES  # the default of a student with a thinner encoder
        have = dict(cfg["train"])
    else:
        want = {**mc.to_dict(), **tc.to_dict()}
        have = {**cfg["model"], **cfg["train"]}
    diff = {k: v for k, v in have.items() if k in want and want[k] != v}
    flags = ""
    if "steps" in diff:
        flags += f" --steps {diff.pop('steps')}"
    if "batch_size" in diff:
        flags += f" --batch {diff.pop('batch_size')}"
    if cfg.get("lr") not in (None, tc.lr):
        flags += f" --lr {cfg['lr']}"
    diff.pop("lr", None)
    if diff:
        flags += " --set " + " ".join(f"{k}={json.dumps(v) if not isinstance(v, str) else v}" for k, v in diff.items())
    return flags


def _thinned_note(layers: int, teacher_layers: int, what: str = "noise-model") -> str:
    """How a student with fewer noise-model (or encoder: ``what``) layers than its teacher
    started (empty if it has as many)."""
    if layers == teacher_layers:
        return ""
    kept = student_layers(teacher_layers, layers, what)
    plural = "s" if layers != 1 else ""
    return (f"; its {layers} {what} layer{plural} started as the teacher's layer{plural} "
            f"{', '.join(map(str, kept))} of {teacher_layers}")


def _distilled_note(cfg: dict) -> str:
    """The card's "distilled from" cell: the targets, the encoder (frozen, or trained with
    the feature term) and the layers a thinner student started from."""
    mc, tmc, tc = cfg["model"], cfg["teacher"]["model"], cfg["train"]
    feats = tc.get("distill_features", 0.0)
    enc = "its encoder, frozen" if not feats else \
        f"its encoder trained, the loss adding {feats:g} x its belief features' relative squared error"
    return (f"`{cfg['teacher']['path']}` (`dare-jax distill`: its {tc['teacher_steps']}-step DDIM samples from "
            f"the same noise; {enc}" + _thinned_note(mc["enc_layers"], tmc["enc_layers"], "encoder")
            + _thinned_note(mc["noise_layers"], tmc["noise_layers"]) + ")")


def _train_command(cfg: dict, run) -> str:
    """The ``train`` (or ``distill``) line that remakes the run."""
    if cfg.get("teacher"):
        head = (f"dare-jax distill {cfg['teacher']['path']} --ddim-steps {cfg['model']['ddim_steps']} "
                f"--teacher-steps {cfg['train']['teacher_steps']}")
        for field, flag in (("noise_layers", "--noise-layers"), ("enc_layers", "--encoder-layers")):
            if cfg["model"][field] != cfg["teacher"]["model"][field]:
                head += f" {flag} {cfg['model'][field]}"
    else:
        head = "dare-jax train"
    return (f"{head} --data {' '.join(cfg['data'])} --out {run} --config {cfg['preset']} --seed {cfg['seed']}"
            f"{_changed(cfg)}{' --init ' + cfg['init'] if cfg.get('init') else ''}  # add --resume after a stop")


def _corpus_meta(meta: dict) -> dict:
    """A corpus manifest's meta; a merged corpus (``demos --workers``) speaks through its first part."""
    return dict(part_metas(meta)[0]) if meta.get("merged") else meta


def _demos_command(path: str, meta: dict) -> str:
    """The ``dare-jax demos`` command that regenerates a corpus, from its manifest meta."""
    workers = len(meta["merged"]) if meta.get("merged") else None
    meta = _corpus_meta(meta)
    if workers:  # merged from --workers parts: the first part's meta without its shard
        meta.pop("shard", None)
    if meta.get("producer") != "dare_jax.data.demos":
        return f"# {path}: written by {meta.get('producer', 'an unknown producer')}"
    cmd = (f"dare-jax demos --maps {shown_maps(str(meta['maps']))} --skip-maps {meta.get('skip_maps', 0)} "
           f"--episodes {meta['episodes']} --seed {meta['seed']} --max-steps {meta['max_steps']} "
           f"--batch {meta.get('batch', DEMOS_LEGACY_BATCH)}")
    if not meta.get("random_start", True):
        cmd += " --no-random-start"
    if meta.get("first_episode"):
        cmd += f" --first-episode {meta['first_episode']}"
    if meta.get("takeover"):
        cmd += f" --takeover {meta['takeover']} --takeover-max {meta['takeover_max']}"
    if meta.get("shard"):
        cmd += f" --shard {meta['shard']}"
    if workers:
        cmd += f" --workers {workers}"
    return cmd + f" --out {path}"


def evaluation_section(eval_results: Path | None) -> list[str]:
    """A card's "Evaluation" lines: the table.md that ``evaluate`` writes beside its results.json."""
    if not (eval_results and Path(eval_results).is_file()):
        return []
    table = Path(eval_results).with_name("table.md")
    if not table.is_file():
        raise DareError(f"{eval_results}: no table.md beside it (evaluate writes both); rerun evaluate")
    return ["## Evaluation", "", table.read_text().rstrip("\n"), ""]


def _temperature_note(meta: dict) -> str:
    t = 1.0 if meta.get("temperature") is None else float(meta["temperature"])
    h = int(meta.get("hot_after") or 0)
    if t == 1.0:
        return ""
    hot = f", 1 from a node's {ordinal(h)} visit" if h else ""
    return f", initial noise x {t:g} (temperature{hot}; not in the paper)"


def _votes_note(meta: dict) -> str:
    v = meta.get("votes") or 1
    if v == 1:
        return ", one sample per plan"
    if meta.get("pick") == "head":
        return f", of {v} samples per plan the hop the hop head scores highest (not in the paper)"
    if meta.get("pick") == "head-escape":
        return (f", of {v} samples per plan the hop the hop head scores highest, the majority hop on a node's "
                f"{ordinal(meta.get('hot_after') or 1)} visit or later (not in the paper)")
    return f", majority hop of {v} samples per plan (not in the paper)"


def _fmt(value, spec: str, missing: str = "-") -> str:
    """``value`` formatted with ``spec``, or ``missing`` when the log holds none (null or absent)."""
    return missing if value is None else format(value, spec)


def provenance(metas: list[dict]) -> str:
    """Where a corpus's episodes come from, read from its manifests: planner, maps, maps left
    out, starts, DAgger takeover (one clause per distinct source)."""
    clauses = []
    for raw in metas:
        m = _corpus_meta(raw)
        if m.get("producer") != "dare_jax.data.demos":
            text = f"written by {m.get('producer', 'an unknown producer')}"
        else:
            planner = "ground-truth planner" if m.get("planner", "optimal") == "optimal" else f"planner {m['planner']}"
            skip = int(m.get("skip_maps") or 0)
            limit = m.get("limit_maps")
            text = (f"{planner} on {shown_maps(str(m['maps'])) if m.get('maps') else 'unknown maps'}"
                    + (f", first {skip} maps left out" if skip else "")
                    + (f", {limit} maps" if limit else "")
                    + (", random starts" if m.get("random_start", True) else ", the maps' starts"))
            if _is_takeover(raw):  # the takeover corpus of an expert corpus already named: "the same"
                text = ("the same, with" if text in clauses else text + ";") + " DAgger takeover by " + str(m["takeover"])
        if text not in clauses:
            clauses.append(text)
    return "; ".join(clauses) or "no manifest meta"


def _is_takeover(meta: dict) -> bool:
    return any(m.get("takeover") for m in part_metas(meta))


def write_card(path: Path, run: Path, weights: Path, meta: dict, eval_results: Path | None = None,
               reproduce: str | None = None) -> Path:
    """The model card of ``weights`` exported from ``run``. Its Reproduce section holds the
    commands of the run itself (its corpora, its training, the export), or ``reproduce``,
    markdown text that replaces them (e.g. the recipe whose last step this export is)."""
    import jax

    cfg = json.loads((Path(run) / "config.json").read_text())
    recs = [json.loads(x) for x in (Path(run) / "metrics.jsonl").read_text().splitlines() if x.strip()]
    vals = [r for r in recs if r["kind"] == "val"]
    rolls = [r for r in recs if r["kind"] == "rollout"]
    train_recs = [r for r in recs if r["kind"] == "train"]
    info = corpus_info([Path(p) for p in cfg["data"]])
    t = training_time(run)
    mc, tc = cfg["model"], cfg["train"]
    # the losses of a run with the hop head include its cross-entropy; a distillation's never
    # do (a student keeps its teacher's head, untrained)
    hop = f"with the hop head's cross-entropy x {mc['hop_loss']:g}" \
        if mc.get("hop_loss", 0) > 0 and not cfg.get("teacher") else ""
    lines = [
        f"# DARE weights: `{weights.name}`", "",
        f"Exported from `{run}` at step {meta['step']} ({'EMA' if meta['ema'] else 'raw'} weights, "
        f"{'best checkpoint by validation loss' if meta['which'] == 'best' else 'latest checkpoint'}"
        f"{'; ' + meta['which_note'] if meta.get('which_note') else ''}).", "",
        "| | |", "|---|---|",
        f"| config | `{cfg['preset']}` preset: d {mc['d_model']} encoder x {mc['enc_layers']} layers, "
        f"d {mc['noise_d']} noise model x {mc['noise_layers']} layer{'s' if mc['noise_layers'] != 1 else ''}, "
        f"K = {mc['diffusion_steps']} |",
        f"| corpus | {', '.join(cfg['data'])}: {info.get('episodes')} episodes, {info.get('steps')} steps "
        f"({provenance(info.get('meta', []))}) |",
        f"| steps | {meta['step']} of a {tc['steps']}-step schedule, batch {tc['batch_size']}, "
        f"peak lr {cfg['lr']}, seed {cfg['seed']} |",
        f"| sampler | DDIM, {mc['ddim_steps']} step{'s' if mc['ddim_steps'] != 1 else ''}"
        f"{_votes_note(meta)}"
        f"{_temperature_note(meta)} |",
        f"| samples seen | {meta['step'] * tc['batch_size']}"
        f"{' (this run; plus those of the model it started from)' if cfg.get('init') or cfg.get('teacher') else ''} |",
        *([f"| initialised from | `{cfg['init']}` (`train --init`: fine-tuned) |"] if cfg.get("init") else []),
        *([f"| distilled from | {_distilled_note(cfg)} |"] if cfg.get("teacher") else []),
        f"| hardware | {jax.devices()[0].device_kind}: {_cpu()}, {os.cpu_count()} cores |",
        f"| wall time | {t['wall_s'] / 3600:.2f} h over {t['sessions']} session(s) |",
        f"| validation loss (EMA{', ' + hop if hop else ''}) | {_fmt(vals[-1].get('val_loss'), '.4f')} at step {vals[-1]['step']} |"
        if vals else "| validation loss | - (no validation split) |",
        f"| open-loop hop accuracy (val, EMA) | {vals[-1]['val_hop_acc']:.1%} (the sampled hop is the expert's) |"
        if vals and vals[-1].get("val_hop_acc") is not None else "| open-loop hop accuracy | - |",
        *([f"| open-loop hop head accuracy (val, EMA) | {vals[-1]['val_head_acc']:.1%} (its most likely hop is "
           "the expert's) |"] if vals and vals[-1].get("val_head_acc") is not None else []),
        f"| last train loss{' (' + hop + ')' if hop else ''} | {_fmt(train_recs[-1].get('loss'), '.4f')} |" if train_recs else "| last train loss | - |",
    ]
    if rolls:
        r = rolls[-1]
        distance = r.get("rollout_distance_m")  # null when no episode finished
        lines.append(f"| closed-loop check | step {r['step']}: {_fmt(r.get('rollout_success'), '.0%')} of "
                     f"{_fmt(r.get('rollout_episodes'), '.0f')} episodes finished"
                     f"{', ' + _fmt(distance, '.1f') + ' m' if distance is not None else ' (no distance to finish)'} |")
    lines += ["", "## Reproduce", ""]
    if reproduce is not None:
        lines += [reproduce.strip("\n"), ""]
    else:
        lines += ["```bash",
                  *[_demos_command(d, m) for d, m in zip(cfg["data"], info.get("meta", []))],
                  _train_command(cfg, run),
                  f"dare-jax export {run} --out {weights} --which {meta['which']}"
                  f"{' --votes ' + str(meta['votes']) if (meta.get('votes') or 1) > 1 else ''}"
                  f"{' --temperature ' + format(meta['temperature'], 'g') if meta.get('temperature') not in (None, 1.0) else ''}"
                  f"{' --hot-after ' + str(meta['hot_after']) if meta.get('hot_after') else ''}"
                  f"{' --pick ' + meta['pick'] if meta.get('pick') in HEAD_PICKS else ''}", "```", ""]
    lines += evaluation_section(eval_results)
    path.write_text("\n".join(lines))
    return path
