"""``dare-jax evaluate`` (planners on a map set) and ``dare-jax demo`` (the main job on an embedded default)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import tyro

from dare_jax.core.config import STEP_CAP
from dare_jax.core.errors import DareError


def weights_by_planner(items: tuple[str, ...], planners: list[str]) -> dict[str, str]:
    """``--weights``: ``NAME=FILE`` per learned planner (``dare=w.npz``, ``ariadne=RUN``), or one
    bare FILE for the single learned planner of the run. Unnamed planners run their shipped file."""
    from dare_jax.evaluation.registry import LEARNED

    out: dict[str, str] = {}
    for item in items:
        name, sep, path = item.partition("=")
        if sep and name in LEARNED:
            pass
        elif sep and name.isidentifier():
            raise DareError(f"--weights {item!r}: {name!r} is not a learned planner ({', '.join(LEARNED)})")
        else:  # a bare path: the one learned planner of the run
            learned = [p for p in planners if p in LEARNED]
            if len(learned) != 1:
                raise DareError(f"--weights {item!r} names no planner and the run has "
                                f"{'no' if not learned else 'two'} learned planners; write --weights dare=FILE "
                                f"--weights ariadne=RUN")
            name, path = learned[0], item
        if name in out:
            raise DareError(f"--weights gives {name!r} twice")
        if name not in planners:
            raise DareError(f"--weights {item!r}: planner {name!r} is not in --planners {','.join(planners)}")
        out[name] = path
    return out


def evaluate(planners: str = "nearest,utility", maps: str = "generated:16:0", out: Path = Path("outputs/eval"),
             limit: int | None = None, max_steps: int = STEP_CAP, seed: int = 0, batch: int = 64,
             gif: bool = False, gif_limit: int | None = None, versus: str | None = None,
             max_frontiers: int | None = None, sensor_footprint: int = 1,
             weights: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = (),
             sampler: Literal["ddim", "ddpm"] = "ddim", ddim_steps: int | None = None, votes: int | None = None,
             temperature: float | None = None, hot_after: int | None = None, skip_maps: int = 0,
             pick: Literal["majority", "head", "head-escape"] | None = None, resume: bool = False) -> None:
    """Evaluate planners on a map set: results.json, table.md, distances.png (and GIFs).

    The learned planners ``dare`` and ``ariadne`` run their shipped weights unless
    ``--weights`` names others, one per planner: ``--weights dare=W.npz --weights
    ariadne=RUN`` (a bare ``--weights FILE`` is the one learned planner of the run).

    Args:
        planners: comma-separated planner names: nearest, utility, nbvp, tare, optimal (the
            ground-truth planner), dare, ariadne.
        maps: a folder of DARE map PNGs, one PNG, or ``generated:N:SEED``.
        out: folder for results.json, table.md, distances.png and gifs/.
        limit: evaluate the first N maps only (in file-name order, after ``--skip-maps``).
        max_steps: the step cap of an episode; an episode that reaches it is marked "capped".
        seed: evaluation seed (the same keys for every planner: a paired comparison).
        batch: episodes rolled out together in one compiled batch.
        gif: write one GIF per episode under gifs/PLANNER/.
        gif_limit: write GIFs for the first N maps only.
        versus: the planner the others are compared with (default: tare when present).
        max_frontiers: padding of the frontier list (raise it when a map overflows).
        sensor_footprint: 1 the documented lidar (the authors' last sensor.py), 3 their earlier
            one (a 3 x 3 patch per ray cell).
        weights: NAME=FILE: DARE takes an exported .npz or a ``train`` RUN folder, ARiADNE a
            ``train-rl`` RUN folder or an ``export-rl`` .npz (repeat the flag per planner).
        sampler: DARE's sampler (ddim, or ddpm as in training).
        ddim_steps: DARE's denoising steps (unset: the file's).
        votes: DARE executes the hop most of V sampled plans choose (not in the paper;
            unset: the file's, see ``export --votes``).
        temperature: scale of DDIM's initial noise (1 as trained, 0 deterministic; not in the
            paper; unset: the file's).
        hot_after: temperature 1 on a node the robot stands on for the N-th time (0 never;
            unset: the file's).
        pick: DARE's choice among its samples: majority, head (the hop its hop head scores
            highest), or head-escape (the head's, but the majority's on a node stood on
            hot_after times or more); not in the paper; unset: the file's.
        skip_maps: leave out the first N maps (``--skip-maps 100 --limit 100`` on the DARE
            train maps: the 100 tuning maps after the 100 evaluation stand-ins).
        resume: take the planners OUT/results.json already holds (written after each one)
            for the same settings, maps, options and weights instead of running them again:
            rerun a stopped evaluation with ``--resume`` and only the planners it had not
            finished run.
    """
    import dataclasses

    from dare_jax.core.config import EnvConfig
    from dare_jax.evaluation.harness import evaluate as run

    names = [p.strip() for p in planners.split(",") if p.strip()]
    files = weights_by_planner(weights, names)
    cfg = EnvConfig(max_steps=max_steps, sensor_footprint=sensor_footprint)
    if max_frontiers:
        cfg = dataclasses.replace(cfg, max_frontiers=max_frontiers)
    opts = {"dare": {"weights": files.get("dare"), "sampler": sampler, "steps": ddim_steps, "votes": votes,
                     "temperature": temperature, "hot_after": hot_after, "pick": pick},
            "ariadne": {"weights": files.get("ariadne")}}
    run(names, maps, out, cfg, seed=seed, limit=limit, batch=batch, gif=gif, gif_limit=gif_limit, versus=versus,
        planner_options=opts, skip=skip_maps, resume=resume)
    print((out / "table.md").read_text())
    print(f"wrote {out}/results.json, table.md, distances.png" + (", gifs/" if gif else ""))


def demo(out: Path = Path("outputs/demo"), n_maps: int = 8, seed: int = 0, planners: str | None = None,
         weights: str | None = None) -> None:
    """The main job on an embedded default: generated maps, batched exploration, table, PNG, GIF.

    Runs the shipped DARE weights (or ``--weights``) beside Nearest and the ground-truth
    planner.

    Args:
        out: folder for the tables, pictures and GIFs.
        n_maps: how many maps to generate.
        seed: seed of the maps and the episodes.
        planners: comma-separated planner names (default: dare,nearest,optimal).
        weights: DARE weights (an exported .npz or a RUN folder; default: the shipped file).
    """
    from dare_jax.evaluation.demo import run_demo

    if planners is None:
        planners = "dare,nearest,optimal"
    run_demo(out, n_maps=n_maps, seed=seed, planners=[p for p in planners.split(",") if p], weights=weights)
