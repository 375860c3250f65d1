"""Model cards: provenance from the corpus manifests, a log's nulls shown as missing (not a
crash), and "best" falling back to the latest checkpoint when a run has no validation."""

from __future__ import annotations

import json
from pathlib import Path

from dare_jax.core.model_config import preset
from dare_jax.data.store import CorpusWriter
from dare_jax.data.synthetic import synthetic_episode
from dare_jax.runs.card import provenance, write_card
from dare_jax.train.weights import has_validation
from tests.helpers import TINY

DEMOS_META = {"producer": "dare_jax.data.demos", "maps": "maps/set-a", "skip_maps": 7, "random_start": False,
              "episodes": 4, "seed": 3, "max_steps": 96, "planner": "optimal"}


def _corpus(path: Path, meta: dict) -> Path:
    with CorpusWriter(path, TINY, meta, 8) as w:
        for i in range(3):
            w.add(synthetic_episode(TINY, i, steps=12, seed=i))
    return path


def _run(tmp_path: Path, corpus: Path, records: list[dict], **model) -> Path:
    import dataclasses

    mc, tc = preset("test")
    mc = dataclasses.replace(mc, **model)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"preset": "test", "model": mc.to_dict(), "train": tc.to_dict(),
                                                  "data": [str(corpus)], "lr": tc.lr, "seed": 0}))
    (run / "metrics.jsonl").write_text("".join(json.dumps({"time": 1000.0 + i, **r}) + "\n"
                                               for i, r in enumerate(records)))
    return run


def test_provenance_comes_from_the_manifests():
    assert provenance([DEMOS_META]) == "ground-truth planner on maps/set-a, first 7 maps left out, the maps' starts"
    dagger = {**DEMOS_META, "random_start": True, "skip_maps": 0, "takeover": "w.npz"}
    assert provenance([dagger]) == "ground-truth planner on maps/set-a, random starts; DAgger takeover by w.npz"
    expert = {**dagger, "takeover": None}  # the expert corpus and its takeover corpus: one clause each, not twice
    assert provenance([expert, dagger]) == \
        "ground-truth planner on maps/set-a, random starts; the same, with DAgger takeover by w.npz"
    merged = {"merged": [{"meta": {**DEMOS_META, "shard": "0/2"}}, {"meta": {**DEMOS_META, "shard": "1/2"}}]}
    assert provenance([merged, {"producer": "tests"}]) == \
        "ground-truth planner on maps/set-a, first 7 maps left out, the maps' starts; written by tests"


def test_the_authors_maps_folder_is_named_by_its_variable_not_its_path(tmp_path, monkeypatch):
    """Cards and evaluation tables print the authors' maps folder as ``$DARE_MAPS_DIR``,
    however its path is spelled (absolute, relative, through a link); any other maps as given."""
    from dare_jax.evaluation.report import markdown_table
    from dare_jax.maps.sources import shown_maps

    maps = tmp_path / "shared" / "train"
    maps.mkdir(parents=True)
    (tmp_path / "link").symlink_to(maps)
    other = tmp_path / "other"
    other.mkdir()
    monkeypatch.setenv("DARE_MAPS_DIR", str(maps))
    monkeypatch.chdir(tmp_path)
    for spelling in (str(maps), "shared/train", "./shared/../shared/train", "link"):
        assert shown_maps(spelling) == "$DARE_MAPS_DIR", spelling
    for spec in (str(other), "nowhere", "generated:4:0"):
        assert shown_maps(spec) == spec
    assert provenance([{**DEMOS_META, "maps": "link"}]).startswith("ground-truth planner on $DARE_MAPS_DIR, first 7")
    results = {"config": {"maps": str(maps), "n_maps": 2, "max_steps": 256, "seed": 0, "skip_maps": 100},
               "planners": {}, "comparisons": {}}
    assert markdown_table(results, None).splitlines()[0] == \
        "Maps: `$DARE_MAPS_DIR` (2 maps after its first 100), step cap 256, seed 0."


def test_card_of_a_run_whose_check_finished_no_episode(tmp_path):
    corpus = _corpus(tmp_path / "corpus", DEMOS_META)
    # RunLog writes non-finite numbers as null: no episode finished, no validation split
    run = _run(tmp_path, corpus, [
        {"kind": "train", "step": 2, "loss": None},
        {"kind": "rollout", "step": 2, "rollout_success": 0.0, "rollout_episodes": 4.0, "rollout_distance_m": None},
    ])
    meta = {"step": 2, "ema": True, "which": "latest", "votes": 1, "temperature": 1.0, "hot_after": 0,
            "which_note": "the run has no validation loss to rank checkpoints by, so the latest was taken"}
    card = write_card(tmp_path / "w.md", run, tmp_path / "w.npz", meta).read_text()
    assert "| closed-loop check | step 2: 0% of 4 episodes finished (no distance to finish) |" in card
    assert "| last train loss | - |" in card
    assert "| validation loss | - (no validation split) |" in card
    assert "latest checkpoint; the run has no validation loss" in card
    assert "first 7 maps left out, the maps' starts" in card
    assert "--skip-maps 7" in card and "--no-random-start" in card  # the reproduce line agrees


def test_has_validation_reads_the_log(tmp_path):
    corpus = _corpus(tmp_path / "corpus", DEMOS_META)
    run = _run(tmp_path, corpus, [{"kind": "train", "step": 2, "loss": 0.5}])
    assert not has_validation(run)
    with open(run / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"kind": "val", "step": 2, "val_loss": None, "time": 2000.0}) + "\n")
    assert not has_validation(run)
    with open(run / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"kind": "val", "step": 4, "val_loss": 0.25, "time": 2001.0}) + "\n")
    assert has_validation(run)


def test_card_says_when_the_losses_include_the_hop_head(tmp_path):
    corpus = _corpus(tmp_path / "corpus", DEMOS_META)
    run = _run(tmp_path, corpus, [{"kind": "train", "step": 2, "loss": 0.5},
                                  {"kind": "val", "step": 2, "val_loss": 0.75, "val_hop_acc": 0.25,
                                   "val_head_acc": 0.5}], hop_loss=0.1)
    meta = {"step": 2, "ema": True, "which": "latest", "votes": 1, "temperature": 1.0, "hot_after": 0}
    card = write_card(tmp_path / "w.md", run, tmp_path / "w.npz", meta).read_text()
    assert "| validation loss (EMA, with the hop head's cross-entropy x 0.1) | 0.7500 at step 2 |" in card
    assert "| last train loss (with the hop head's cross-entropy x 0.1) | 0.5000 |" in card
    assert "hop_loss=0.1" in card  # the reproduce line trains with it
    assert "| open-loop hop head accuracy (val, EMA) | 50.0% (its most likely hop is the expert's) |" in card
    # planning with the head: the sampler line and the export line say so
    card = write_card(tmp_path / "w.md", run, tmp_path / "w.npz", {**meta, "votes": 5, "pick": "head"}).read_text()
    assert "of 5 samples per plan the hop the hop head scores highest (not in the paper)" in card
    assert "--votes 5 --pick head" in card and "majority" not in card
    # the head giving way to the majority on a hot node
    card = write_card(tmp_path / "w.md", run, tmp_path / "w.npz",
                      {**meta, "votes": 5, "temperature": 0.5, "hot_after": 3, "pick": "head-escape"}).read_text()
    assert ("of 5 samples per plan the hop the hop head scores highest, the majority hop on a node's 3rd visit "
            "or later (not in the paper)") in card
    assert "--votes 5 --temperature 0.5 --hot-after 3 --pick head-escape" in card


def test_card_takes_a_given_reproduce_section(tmp_path):
    """``reproduce`` text replaces the run's own commands (a recipe's last export names the recipe)."""
    corpus = _corpus(tmp_path / "corpus", DEMOS_META)
    run = _run(tmp_path, corpus, [{"kind": "train", "step": 2, "loss": 0.5}])
    meta = {"step": 2, "ema": True, "which": "latest", "votes": 1, "temperature": 1.0, "hot_after": 0}
    text = "Made by `recipe.sh`: 1.00 h.\n\n```bash\nrecipe.sh FOLDER\n```\n"
    card = write_card(tmp_path / "w.md", run, tmp_path / "w.npz", meta, reproduce=text).read_text()
    section = card.split("## Reproduce\n\n", 1)[1]
    assert section.startswith(text) and "dare-jax" not in section
    assert "dare-jax train" in write_card(tmp_path / "v.md", run, tmp_path / "v.npz", meta).read_text()
