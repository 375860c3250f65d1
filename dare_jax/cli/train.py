"""``dare-jax train``, ``sweep`` and ``export`` (the DARE policy); ``train-rl`` and ``export-rl``
(the ARiADNE baseline); ``parse_overrides``, the ``--set FIELD=VALUE`` reader they share."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from dare_jax.cli.flags import Preset, RLPreset
from dare_jax.core.errors import DareError
from dare_jax.core.jsonsafe import finite_or_none


def parse_overrides(items) -> dict:
    """``["lr=1e-3", "augment=true", "prediction=sample"]`` -> a dict (JSON values, else strings)."""
    out = {}
    for item in items:
        key, eq, val = item.partition("=")
        if not eq or not key:
            raise DareError(f"--set takes FIELD=VALUE, got {item!r}")
        try:
            out[key] = json.loads(val)
        except json.JSONDecodeError:
            out[key] = val
    return out


def train(data: list[Path], out: Path, config: Preset = "cpu", steps: int | None = None, seed: int = 0,
          resume: bool = False, lr: float | None = None, batch: int | None = None, stop_at: int | None = None,
          rollout_maps: str | None = None, rollout_every: int | None = None, set: tuple[str, ...] = (),
          init: str | None = None) -> None:
    """Train the DARE policy on a corpus (``--config paper|cpu|test``); resumable with ``--resume``.

    ``--init WEIGHTS`` (an exported .npz or a RUN folder) starts from a trained model of the
    same config: fine-tuning, e.g. on the corpus together with a ``demos --takeover`` one. A
    config with more layers (``--set enc_layers=6`` over a 4-layer file) grows the model: the
    new layers are appended as the identity, so training starts from the file's planner.

    ``--set FIELD=VALUE ...`` overrides model or training config fields of the preset (for
    example ``--set prediction=sample augment=true dropout=0``); the run folder records them.

    Data-parallel over all devices (``DARE_JAX_CPU_DEVICES=N`` splits the CPU; on several
    hosts launch one process per host with ``DARE_JAX_DISTRIBUTED=1`` and JAX's usual
    coordinator variables).

    Args:
        data: corpus folders (``demos`` output); several train together.
        out: the run folder (config, checkpoints, metrics, TensorBoard logs).
        config: the model and training preset.
        steps: training steps of the schedule (unset: the preset's).
        seed: seed of the initial weights, the data order and the noise.
        resume: continue the run in OUT from its newest intact checkpoint.
        lr: peak learning rate (unset: the preset's).
        batch: samples per step (unset: the preset's).
        stop_at: end this session at step N of the ``--steps`` schedule (resume later).
        rollout_maps: maps of the closed-loop checks during training (default: the corpora's, past the maps they left out).
        rollout_every: steps between closed-loop checks (0: none; default: the preset's).
        set: FIELD=VALUE overrides of model or training config fields.
        init: start from these weights (an exported .npz or a RUN folder).
    """
    _run_one(config, data, out, seed, lr, batch, rollout_every, parse_overrides(set), steps=steps, resume=resume,
             stop_at=stop_at, rollout_maps=rollout_maps, init=init)


def _run_one(config: str, data: list[Path], out: Path, seed: int, lr: float | None, batch: int | None,
             rollout_every: int | None, overrides: dict, **kw) -> None:
    """One training run (``train`` or ``distill``): ``--batch`` and ``--rollout-every`` as
    config overrides, the preset's peak lr unless ``--lr``; prints its summary."""
    from dare_jax.runs.runtime import maybe_initialize_distributed
    from dare_jax.train.loop import RunSpec
    from dare_jax.train.loop import train as run

    maybe_initialize_distributed()
    from dare_jax.core.model_config import preset

    _, tc = preset(config)
    if batch is not None:
        overrides["batch_size"] = batch
    if rollout_every is not None:
        overrides["rollout_every"] = rollout_every
    res = run(config, data, [RunSpec(out, seed, tc.lr if lr is None else lr)], overrides=overrides, **kw)
    print(json.dumps(finite_or_none(res[0])))


def distill(teacher: tyro.conf.Positional[Annotated[str, tyro.conf.arg(metavar="TEACHER")]], data: list[Path],
            out: Path, ddim_steps: int = 1,
            teacher_steps: int | None = None, noise_layers: int | None = None, encoder_layers: int | None = None,
            config: Preset = "cpu", steps: int | None = 2000, seed: int = 0,
            resume: bool = False, lr: float | None = None, batch: int | None = None, stop_at: int | None = None,
            rollout_maps: str | None = None, rollout_every: int | None = None, set: tuple[str, ...] = ()) -> None:
    """Distil a DARE weights file (the teacher) into a few-step student; resumable with ``--resume``.

    The student is the teacher's model sampling in ``--ddim-steps`` (1 or 2: one network
    call per step) and predicting the clean sample. It starts as the teacher, keeps the
    teacher's encoder (frozen), and its noise model learns to reproduce, from the same
    initial noise, the teacher's ``--teacher-steps`` DDIM sample (unset: the teacher's own
    steps) on the observations of the corpus; the noise's scale is drawn uniformly from
    [``distill_temperature``, 1] (``--set distill_temperature=0.5``, the default), so the
    student also follows the teacher at lower sampling temperatures. With ``--noise-layers N``
    the student's noise model has N of the teacher's layers (evenly spaced, first and last
    kept: ``core.model_config.student_layers``), a smaller and faster sampler. With
    ``--encoder-layers N`` the student's encoder keeps N of the teacher's encoder layers (chosen
    alike) and trains: it conditions the student's samples, and the loss adds the relative
    squared error of its belief features against the teacher's (weight ``--set
    distill_features=W``, 1 by default), a faster encoder for the robot. A training run in
    every other way (``train``): its folder, checkpoints, logs and closed-loop checks;
    export the student with ``dare-jax export OUT`` (it takes the teacher's votes,
    temperature, hot-after and pick unless given others; a teacher's hop head is the
    student's, untrained).

    Args:
        teacher: the teacher's weights (an exported .npz or a RUN folder).
        data: corpus folders (``demos`` output) whose observations the student learns on.
        out: the run folder.
        ddim_steps: the student's DDIM steps.
        teacher_steps: the teacher's DDIM steps for the targets (unset: its own).
        noise_layers: the student's noise-model layers, 1 to the teacher's (unset: the teacher's).
        encoder_layers: the student's encoder layers, 1 to the teacher's (unset: the teacher's,
            frozen).
        config: the training preset (optimiser, batch, logging); the model is the teacher's.
        steps: training steps of the schedule.
        seed: seed of the data order and the noise.
        resume: continue the run in OUT from its newest intact checkpoint.
        lr: peak learning rate (unset: the preset's).
        batch: samples per step (unset: the preset's).
        stop_at: end this session at step N of the ``--steps`` schedule (resume later).
        rollout_maps: maps of the closed-loop checks during training (default: the corpora's, past the maps they left out).
        rollout_every: steps between closed-loop checks (0: none; default: the preset's).
        set: FIELD=VALUE overrides of training config fields.
    """
    overrides = {**parse_overrides(set), "ddim_steps": ddim_steps}
    if teacher_steps is not None:  # unset: the teacher's own (the training loop reads it from the teacher)
        overrides["teacher_steps"] = teacher_steps
    if noise_layers is not None:  # unset: the teacher's
        overrides["noise_layers"] = noise_layers
    if encoder_layers is not None:
        overrides["enc_layers"] = encoder_layers
    _run_one(config, data, out, seed, lr, batch, rollout_every, overrides, steps=steps, resume=resume,
             stop_at=stop_at, rollout_maps=rollout_maps, teacher=teacher)


def _sampler_defaults(run_config: dict, votes, temperature, hot_after, pick, mc) -> tuple[int, float, int, str]:
    """Export's sampler settings: those given, else a distilled run's teacher's (read from the
    teacher's file when it is still the one the run learned from), else 1, 1, 0 and "majority"."""
    from dare_jax.core.weights import read_weights
    from dare_jax.model.export import checked_sampler
    from dare_jax.train.loop import file_sha256

    schedule = None
    tea = run_config.get("teacher") or {}
    path = Path(tea.get("path", ""))
    if tea and path.is_file() and file_sha256(path) == tea.get("sha256"):
        schedule = read_weights(path)[1].get("schedule")
    return checked_sampler(schedule, votes, temperature, hot_after, pick, mc)


def sweep(file: tyro.conf.Positional[Path], out: Path | None = None) -> None:
    """Run a grid of training runs from a sweep file (runs sharing shapes train under one jit).

    Args:
        file: the sweep file (JSON: config, data, grid, ...; ``"kind": "ariadne"`` for RL runs).
        out: the sweep folder (unset: the file's ``out``).
    """
    from dare_jax.runs.sweep import load_sweep, sweep_folder

    spec = load_sweep(file)
    folder = sweep_folder(spec, file, out)
    if spec.get("kind", "dare") == "ariadne":
        from dare_jax.rl.sweep import run_rl_sweep

        run_rl_sweep(spec, folder)
    else:
        from dare_jax.train.sweep import run_sweep

        run_sweep(file, folder)
    print((folder / "summary.md").read_text())


def export(run: tyro.conf.Positional[Path], out: Path = Path("weights.npz"), ema: bool = True,
           which: Literal["best", "latest"] = "best", card: bool = True, eval_results: Path | None = None,
           votes: int | None = None, temperature: float | None = None, hot_after: int | None = None,
           pick: Literal["majority", "head", "head-escape"] | None = None, reproduce: Path | None = None) -> None:
    """Export a run's (EMA) weights to a NumPy .npz with a JSON manifest (``--which best|latest``).

    ``--votes V`` records the planners' default for the file: sample V hop sequences per
    plan and execute the majority's hop (``evaluate``, ``demo`` and the onboard planner);
    ``--temperature T`` their scale of DDIM's initial noise (1 as trained), ``--hot-after
    N`` the visit of a node from which they sample at temperature 1 (0 never), and ``--pick
    head`` has them execute instead the samples' hop the hop head scores highest (a model
    trained with ``--set hop_loss=W``; the file keeps its head).

    Also writes a model card beside it (OUT with .md: corpus, config, steps, samples seen,
    hardware, wall time, validation loss, the commands; ``--eval-results results.json``
    adds an evaluation table).

    Args:
        run: the training run folder.
        out: the weight file to write.
        ema: export the EMA weights (the default) or the raw ones.
        which: the checkpoint: best by validation loss (the latest when the run has no
            validation episodes, said on stderr), or the latest.
        card: write the model card beside OUT.
        eval_results: an ``evaluate`` results.json whose table goes into the card.
        votes: the planners' default number of sampled plans per step (unset: 1, or a
            distilled run's teacher's).
        temperature: the planners' default scale of DDIM's initial noise (unset: 1, or the
            teacher's).
        hot_after: the planners' default visit from which a node is sampled at temperature 1
            (unset: 0, or the teacher's).
        pick: the planners' default choice among the samples: majority (the hop most choose),
            head (the one the hop head scores highest) or head-escape (the head's, but the
            majority's on a node stood on hot_after times or more) (unset: majority, or the
            teacher's).
        reproduce: a markdown file whose text is the card's Reproduce section, instead of the
            run's own commands (a recipe's last step names the recipe).
    """
    from dare_jax.model.export import export_params
    from dare_jax.train.loop import read_run_config
    from dare_jax.train.weights import load_run_params

    text = None
    if reproduce is not None:
        try:
            text = Path(reproduce).read_text()
        except (OSError, UnicodeDecodeError) as e:
            raise DareError(f"--reproduce {reproduce}: cannot read it as text "
                            f"({getattr(e, 'strerror', None) or e})") from None
        if not text.strip():
            raise DareError(f"--reproduce {reproduce}: the file is empty")
    mc, params, info = load_run_params(run, None, which=which, ema=ema)
    if info.get("which_note"):
        print(f"dare-jax: export --which {which}: {info['which_note']}", file=sys.stderr)
    _, tc, cfg, raw = read_run_config(run)
    votes, temperature, hot_after, pick = _sampler_defaults(raw, votes, temperature, hot_after, pick, mc)
    meta = {"run": str(run), "step": info["step"], "ema": ema, "which": info["which"],
            **({"which_note": info["which_note"]} if info.get("which_note") else {}),
            "samples_seen": info["step"] * tc.batch_size, "preset": raw.get("preset"),
            "data": raw.get("data"), "metrics": info.get("metrics"), "votes": votes,
            "temperature": temperature, "hot_after": hot_after, "pick": pick}
    path = export_params(params, mc, cfg, out, meta, votes=votes, temperature=temperature, hot_after=hot_after,
                         pick=pick)
    if card:
        from dare_jax.runs.card import write_card

        write_card(path.with_suffix(".md"), run, path, meta, eval_results, reproduce=text)
    print(json.dumps({"out": str(path), "bytes": path.stat().st_size, **meta}))


def train_rl(out: Path, config: RLPreset = "cpu", steps: int = 1000, seed: int = 0, maps: str | None = None,
             skip_maps: int = 0, resume: bool = False, stop_at: int | None = None, set: tuple[str, ...] = ()) -> None:
    """Train the ARiADNE baseline (discrete SAC, ``--config paper|cpu|test``); resumable with ``--resume``.

    ``--steps`` counts iterations (each: every environment hops ``collect_steps`` times, then
    ``updates`` SAC updates); ``--maps`` a map spec (unset: the preset's); ``--set
    FIELD=VALUE ...`` overrides RLConfig fields; ``--stop-at N`` ends the session at iteration N.

    Args:
        out: the run folder.
        config: the RL preset.
        steps: training iterations.
        seed: seed of the weights, the maps' order and the exploration.
        maps: map spec of the training episodes (unset: the preset's).
        skip_maps: leave out the first N maps (the evaluation stand-ins).
        resume: continue the run in OUT from its latest checkpoint.
        stop_at: end this session at iteration N.
        set: FIELD=VALUE overrides of RLConfig fields.
    """
    from dare_jax.rl.loop import train_rl as run

    res = run(config, out, steps, seed=seed, maps=maps, skip_maps=skip_maps, resume=resume, stop_at=stop_at,
              overrides=parse_overrides(set), progress=True)
    print(json.dumps(finite_or_none(res)))


def export_rl(run: tyro.conf.Positional[Path], out: Path = Path("ariadne.npz"), card: bool = True,
              eval_results: Path | None = None) -> None:
    """Export a ``train-rl`` run's policy (latest checkpoint) to a NumPy .npz, with a model card beside it.

    The card is OUT with .md; ``--eval-results results.json`` adds the evaluation table.
    ``dare-jax evaluate --planners ariadne --weights ariadne=OUT`` runs it.

    Args:
        run: the ``train-rl`` run folder.
        out: the weight file to write.
        card: write the model card beside OUT.
        eval_results: an ``evaluate`` results.json whose table goes into the card.
    """
    from dare_jax.rl.export import export_policy, write_card

    path, meta = export_policy(run, out)
    if card:
        write_card(path.with_suffix(".md"), run, path, meta, eval_results)
    print(json.dumps({"out": str(path), "bytes": path.stat().st_size, **meta}))
