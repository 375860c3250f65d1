"""``dare-jax demos`` (generate or resume a demonstration corpus) and ``dare-jax demos info``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import tyro

from dare_jax.core.config import STEP_CAP
from dare_jax.core.errors import DareError
from dare_jax.core.jsonsafe import finite_or_none


def demos(maps: str = "generated:64:0", episodes: int = 64, seed: int = 0, out: Path = Path("corpora/demo"),
          shard: str | None = None, workers: int = 1, batch: int = 1, max_steps: int = STEP_CAP,
          random_start: bool = True, shard_episodes: int = 64,
          limit: Annotated[int | None, tyro.conf.arg(aliases=("--limit-maps",))] = None,
          skip_maps: int = 0, first_episode: int = 0, takeover: str | None = None, takeover_max: int = 64,
          sensor_footprint: int = 1) -> None:
    """Generate (or resume) a demonstration corpus with the ground-truth planner.

    ``--sensor-footprint 1`` (default) is the documented lidar, 3 the authors' earlier 3 x 3
    patch (the corpus records it; training follows the corpus).

    ``--workers W`` runs W single-threaded processes on the shards i/W of the episode range
    (each a resumable corpus under OUT.parts/), then merges them into OUT.
    ``--takeover WEIGHTS`` (DARE ``.npz`` or RUN) gathers DAgger-style data: DARE drives
    each episode for a random 1..``--takeover-max`` steps, the ground-truth planner
    finishes it, and only its steps are stored. ``--first-episode N`` offsets the episode
    indices, so the corpus can train beside another one (indices must be disjoint).

    Args:
        maps: a folder of DARE map PNGs, one PNG, or ``generated:N:SEED``.
        episodes: episodes to generate (episode i runs on map i mod the number of maps).
        seed: seed of the episodes (starts and planner noise); same seed, same corpus.
        out: the corpus folder (resumable: a rerun continues where it stopped).
        shard: ``i/N``: this process writes shard i of N (one per machine; merge them).
        workers: W processes on this machine, one shard each, merged into OUT.
        batch: episodes rolled out together (1 is the fastest on a CPU: a vmapped step waits on its slowest episode).
        max_steps: the step cap of an episode (a capped episode is recorded as failed).
        random_start: start each episode at a random free cell (else at the map's start).
        shard_episodes: episodes per shard file.
        limit: use the first N maps (after ``--skip-maps``).
        skip_maps: leave out the first N maps (the evaluation stand-ins).
        first_episode: index of the first episode.
        takeover: DARE weights (an .npz or a RUN folder) that drive the start of each episode.
        takeover_max: DARE drives a random 1..N steps before the ground truth takes over.
        sensor_footprint: 1 the documented lidar, 3 the authors' earlier 3 x 3 patch.
    """
    if workers > 1:
        if shard is not None:
            raise DareError("--workers and --shard cannot be combined: run one --shard per machine, "
                            "or --workers on one machine")
        from dare_jax.data.demos import run_workers

        args = ["--maps", maps, "--episodes", str(episodes), "--seed", str(seed), "--batch", str(batch),
                "--max-steps", str(max_steps), "--shard-episodes", str(shard_episodes),
                "--random-start" if random_start else "--no-random-start"]
        if limit is not None:
            args += ["--limit", str(limit)]
        if skip_maps:
            args += ["--skip-maps", str(skip_maps)]
        if first_episode:
            args += ["--first-episode", str(first_episode)]
        if takeover:
            args += ["--takeover", str(takeover), "--takeover-max", str(takeover_max)]
        args += ["--sensor-footprint", str(sensor_footprint)]
        print(json.dumps(run_workers(args, Path(out), workers)))
        return
    from dare_jax.core.config import EnvConfig
    from dare_jax.data.demos import generate
    from dare_jax.train.weights import load_weights

    res = generate(maps, episodes, seed, out, EnvConfig(max_steps=max_steps, sensor_footprint=sensor_footprint),
                   shard=shard, batch=batch,
                   random_start=random_start, shard_episodes=shard_episodes, limit_maps=limit,
                   skip_maps=skip_maps, first_episode=first_episode, takeover=takeover, takeover_max=takeover_max,
                   load_weights=load_weights)
    print(json.dumps(finite_or_none(res)))


def info(corpus: tyro.conf.Positional[list[Path]], verify: bool = False,
         json_out: Annotated[bool, tyro.conf.arg(name="json")] = False) -> None:
    """Counts and statistics of one or more corpus folders (``--verify``: checksum every shard).

    From the manifests; a shard file that is missing (or, with ``--verify``, corrupt) ends it
    with exit status 1 after the summary.

    Args:
        corpus: corpus folders.
        verify: read every shard and check its size and sha256 against the manifest (a
            corpus copied between machines, before hours of training on it).
        json_out: one JSON line instead of indented JSON.
    """
    from dare_jax.data.info import corpus_info

    res = corpus_info(corpus, verify=verify)
    print(json.dumps(res, indent=None if json_out else 2), flush=True)
    bad = res["missing_shards"] + res.get("corrupt_shards", [])
    if bad:
        what = " and ".join(f"{len(res[k])} {k.split('_')[0]}" for k in ("missing_shards", "corrupt_shards")
                            if res.get(k))
        raise DareError(f"corpus {', '.join(map(str, corpus))}: {what} of {res['shards']} shards "
                        f"(first: {bad[0]})")
