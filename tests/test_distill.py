"""Distillation: a few-step student of a weights file, trained by the training loop."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dare_jax.core.errors import DareError
from dare_jax.core.model_config import preset
from dare_jax.train.loop import RunSpec, train
from tests.helpers import TINY

FAST = {"val_every": 3, "ckpt_every": 3, "log_every": 1, "rollout_every": 0, "val_batches": 1, "batch_size": 4,
        "ddim_steps": 1, "teacher_steps": 5}
STEPS = 6


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _cli(capsys, *args) -> tuple[int, str]:
    """``dare-jax ARGS`` in this process (no second JAX start): its status and what it wrote to stderr."""
    from dare_jax.cli import main

    capsys.readouterr()
    rc = main([str(a) for a in args])
    return rc, capsys.readouterr().err


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    """The test preset's initial weights as an exported file (epsilon prediction, 5 DDIM steps,
    3 votes at temperature 0.5, 1 from a node's 2nd visit; a hop head, which picks)."""
    from dare_jax.model.export import export_params
    from dare_jax.train.loop import new_states

    mc, tc = preset("test")
    mc = dataclasses.replace(mc, hop_loss=0.1)
    params = jax.tree_util.tree_map(lambda x: x[0], new_states(mc, tc, TINY, [3], [1e-3]).ema)
    return export_params(params, mc, TINY, tmp_path_factory.mktemp("teacher") / "teacher.npz", votes=3,
                         temperature=0.5, hot_after=2, pick="head")


def test_the_loss_is_zero_for_a_student_that_samples_as_its_teacher(teacher):
    """The targets and the student's sample come from the same noise and condition: a
    student equal to the teacher, in the teacher's steps, has loss 0; another has not."""
    from dare_jax.model.policy import fresh_params
    from dare_jax.train.loop import _sample_graph
    from dare_jax.train.step import distill_loss
    from dare_jax.train.weights import load_weights

    tmc, tparams, _ = load_weights(teacher, TINY)
    tmc = dataclasses.replace(tmc, prediction="sample")  # no clipping happens at these small outputs
    _, tc = preset("test")
    tc = dataclasses.replace(tc, teacher_steps=tmc.ddim_steps)
    g = _sample_graph(tmc, TINY, 32)
    keys = jax.random.split(jax.random.key(0), g.n_graphs // tmc.obs_horizon)
    same = distill_loss(tmc, tmc, tc, tparams, tparams, g, keys)
    assert float(jnp.max(same)) < 1e-10
    other = fresh_params(tmc, TINY, seed=9)
    assert float(jnp.min(distill_loss(tmc, tmc, tc, other, tparams, g, keys))) > 1e-4
    # with a trained encoder the features' error joins the loss: still 0 for the teacher itself
    tc_f = dataclasses.replace(tc, distill_features=1.0)
    assert float(jnp.max(distill_loss(tmc, tmc, tc_f, tparams, tparams, g, keys))) < 1e-10
    leaves, tree = jax.tree_util.tree_flatten(tparams["encoder"])
    noisy = [x + 0.1 * jax.random.normal(jax.random.key(i), x.shape) for i, x in enumerate(leaves)]
    moved = {**tparams, "encoder": jax.tree_util.tree_unflatten(tree, noisy)}  # other features, same noise model
    assert float(jnp.max(distill_loss(tmc, tmc, tc, moved, tparams, g, keys))) < 1e-10  # frozen: the teacher's features
    assert float(jnp.min(distill_loss(tmc, tmc, tc_f, moved, tparams, g, keys))) > 1e-3


def test_distill_freezes_the_encoder_resumes_exactly_and_exports_a_planner(tiny_corpus, teacher, tmp_path, capsys):
    from dare_jax.model.planner import load_dare
    from dare_jax.onboard.planner import OnboardPlanner
    from dare_jax.train.weights import load_run_params, load_weights

    _, tparams, _ = load_weights(teacher, TINY)
    full = tmp_path / "full"
    res = train("test", [tiny_corpus], [RunSpec(full, 0, 1e-3)], steps=STEPS, overrides=FAST, progress=False,
                teacher=str(teacher))
    assert res[0]["step"] == STEPS
    cfg = json.loads((full / "config.json").read_text())
    assert cfg["teacher"]["path"] == str(teacher) and cfg["model"]["ddim_steps"] == 1
    assert cfg["model"]["prediction"] == "sample" and cfg["train"]["teacher_steps"] == 5
    mc, student, _ = load_run_params(full, TINY)
    assert mc.ddim_steps == 1
    for a, b in zip(_leaves(tparams["encoder"]), _leaves(student["encoder"])):
        np.testing.assert_array_equal(a, b)  # frozen: no update, no weight decay
    assert any(not np.array_equal(a, b) for a, b in zip(_leaves(tparams["noise"]), _leaves(student["noise"])))
    recs = [json.loads(x) for x in (full / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss"]) for r in recs if r["kind"] == "train")
    assert any(r["kind"] == "val" for r in recs)

    # stopped at step 3 and resumed: the same state as the uninterrupted run
    part = tmp_path / "part"
    train("test", [tiny_corpus], [RunSpec(part, 0, 1e-3)], steps=STEPS, stop_at=3, overrides=FAST, progress=False,
          teacher=str(teacher))
    train("test", [tiny_corpus], [RunSpec(part, 0, 1e-3)], steps=STEPS, resume=True, overrides=FAST, progress=False,
          teacher=str(teacher))
    for a, b in zip(_leaves(load_run_params(full, TINY, which="latest")[1]),
                    _leaves(load_run_params(part, TINY, which="latest")[1])):
        np.testing.assert_array_equal(a, b)

    # a changed teacher file is refused on resume, and so is a teacher with --init
    changed = tmp_path / "changed.npz"
    changed.write_bytes(teacher.read_bytes() + b"\0")
    with pytest.raises(DareError):
        train("test", [tiny_corpus], [RunSpec(part, 0, 1e-3)], steps=STEPS, resume=True, overrides=FAST,
              progress=False, teacher=str(changed))
    with pytest.raises(DareError, match="leave out --init"):
        train("test", [tiny_corpus], [RunSpec(tmp_path / "x", 0, 1e-3)], steps=STEPS, overrides=FAST,
              progress=False, teacher=str(teacher), init=str(teacher))
    with pytest.raises(DareError, match="needs a teacher"):
        train("test", [tiny_corpus], [RunSpec(tmp_path / "y", 0, 1e-3)], steps=STEPS, overrides=FAST,
              progress=False)

    # exported, the student is a one-step DARE file for the JAX and the NumPy planners, with its
    # teacher's sampler settings unless export is given others
    out = tmp_path / "student.npz"
    assert _cli(capsys, "export", full, "--out", out)[0] == 0
    assert load_dare(str(out), TINY).description.startswith("DARE diffusion policy (ddim, 1 step, the hop head of 3")
    planner = OnboardPlanner.from_file(out, seed=0)
    assert planner.policy.ddim_steps == 1
    assert (planner.votes, planner.temperature, planner.hot_after, planner.pick) == (3, 0.5, 2, "head")
    np.testing.assert_array_equal(planner.policy.hop["kernel"], np.asarray(tparams["hop"]["kernel"]))  # the teacher's
    one = tmp_path / "one.npz"
    assert _cli(capsys, "export", full, "--out", one, "--votes", "1", "--no-card")[0] == 0
    assert OnboardPlanner.from_file(one, seed=0).votes == 1
    card = out.with_suffix(".md").read_text()
    assert f"| distilled from | `{teacher}`" in card and "DDIM, 1 step," in card
    assert "cross-entropy" not in card  # a distillation's loss has none
    assert (f"dare-jax distill {teacher} --ddim-steps 1 --teacher-steps 5 --data {tiny_corpus} --out {full} "
            f"--config test --seed 0 --steps {STEPS}") in card


def test_distill_command_names_a_bad_teacher(tiny_corpus, tmp_path, capsys):
    rc, err = _cli(capsys, "distill", tmp_path / "none.npz", "--data", tiny_corpus, "--out", tmp_path / "s",
                   "--config", "test")
    assert rc != 0 and "Traceback" not in err
    assert "none.npz" in err and len(err.strip().splitlines()) == 1


def test_a_student_with_fewer_noise_layers_starts_from_evenly_spaced_teacher_layers(tiny_corpus, teacher, tmp_path, capsys):
    """``--noise-layers``: the student's noise model keeps some of its teacher's layers (first
    and last, evenly spaced between); more layers than the teacher's, or another width, is
    refused. (The slow test below trains such a student.)"""
    from dare_jax.core.model_config import student_layers
    from dare_jax.model.policy import thin_params
    from dare_jax.train.weights import load_weights

    assert student_layers(4, 2) == [0, 3] and student_layers(8, 3) == [0, 4, 7] and student_layers(5, 5) == [0, 1, 2, 3, 4]
    assert student_layers(4, 1) == [0]
    with pytest.raises(DareError):
        student_layers(2, 3)
    tmc, tparams, _ = load_weights(teacher, TINY)
    thin = thin_params(tparams, tmc, dataclasses.replace(tmc, noise_layers=1))
    assert sorted(k for k in thin["noise"] if k.startswith("layer")) == ["layer0"]
    for a, b in zip(_leaves(thin["noise"]["layer0"]), _leaves(tparams["noise"]["layer0"])):
        np.testing.assert_array_equal(a, b)
    for name in ("head", "input_emb", "cond_fc1", "ln_f"):
        for a, b in zip(_leaves(thin["noise"][name]), _leaves(tparams["noise"][name])):
            np.testing.assert_array_equal(a, b)
    with pytest.raises(DareError, match="noise_d"):
        thin_params(tparams, tmc, dataclasses.replace(tmc, noise_d=2 * tmc.noise_d))
    rc, err = _cli(capsys, "distill", teacher, "--data", tiny_corpus, "--out", tmp_path / "more", "--config", "test",
                   "--noise-layers", "3")
    assert rc != 0 and "Traceback" not in err and "--noise-layers 3" in err


@pytest.mark.slow  # three distillation runs of their own compile and an export: ~20 s
def test_a_student_with_fewer_noise_layers_trains_resumes_exactly_and_exports(tiny_corpus, teacher, tmp_path, capsys):
    """A one-layer noise model student trains (its encoder frozen), resumes exactly, exports
    to both planners, and its card's command and cell say how it started."""
    from dare_jax.model.planner import load_dare
    from dare_jax.onboard.planner import OnboardPlanner
    from dare_jax.train.weights import load_run_params, load_weights

    tmc, tparams, _ = load_weights(teacher, TINY)
    fast = {**FAST, "noise_layers": 1}
    run = tmp_path / "thin"
    train("test", [tiny_corpus], [RunSpec(run, 0, 1e-3)], steps=STEPS, overrides=fast, progress=False,
          teacher=str(teacher))
    part = tmp_path / "thin-part"
    train("test", [tiny_corpus], [RunSpec(part, 0, 1e-3)], steps=STEPS, stop_at=3, overrides=fast, progress=False,
          teacher=str(teacher))
    train("test", [tiny_corpus], [RunSpec(part, 0, 1e-3)], steps=STEPS, resume=True, overrides=fast, progress=False,
          teacher=str(teacher))
    mc, student, _ = load_run_params(run, TINY, which="latest")
    assert mc.noise_layers == 1 and "layer1" not in student["noise"]
    for a, b in zip(_leaves(student), _leaves(load_run_params(part, TINY, which="latest")[1])):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(_leaves(tparams["encoder"]), _leaves(student["encoder"])):
        np.testing.assert_array_equal(a, b)
    out = tmp_path / "thin.npz"
    assert _cli(capsys, "export", run, "--out", out)[0] == 0
    from dare_jax.model.export import load_weights as load_file

    assert load_file(out, TINY)[0].noise_layers == 1
    assert load_dare(str(out), TINY).description.startswith("DARE diffusion policy (ddim, 1 step")
    assert OnboardPlanner.from_file(out, seed=0).policy.mc.noise_layers == 1
    card = out.with_suffix(".md").read_text()
    assert "--teacher-steps 5 --noise-layers 1 --data" in card and "its 1 noise-model layer started as the teacher's layer 0 of 2" in card
    assert "noise model x 1 layer," in card


def test_a_student_with_fewer_encoder_layers_trains_its_encoder(tiny_corpus, teacher, tmp_path, capsys):
    """``--encoder-layers``: the student's encoder keeps some of its teacher's layers and
    trains (on the sample loss and its features' error); it exports, plans on the NumPy
    planner with that many layers, and its card's command and cell say so. A frozen thinner
    encoder, or more layers than the teacher's, is refused."""
    from dare_jax.model.export import load_weights as load_file
    from dare_jax.onboard.planner import OnboardPlanner
    from dare_jax.train.weights import load_run_params, load_weights

    tmc, tparams, _ = load_weights(teacher, TINY)
    assert tmc.enc_layers == 2
    run = tmp_path / "enc"
    train("test", [tiny_corpus], [RunSpec(run, 0, 1e-3)], steps=STEPS, overrides={**FAST, "enc_layers": 1},
          progress=False, teacher=str(teacher))
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["model"]["enc_layers"] == 1 and cfg["train"]["distill_features"] == 1.0
    mc, student, _ = load_run_params(run, TINY, which="latest")
    assert mc.enc_layers == 1 and "layer1" not in student["encoder"]
    assert any(not np.array_equal(a, b) for a, b in zip(_leaves(tparams["encoder"]["layer0"]),
                                                        _leaves(student["encoder"]["layer0"])))
    recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss"]) for r in recs if r["kind"] == "train")
    out = tmp_path / "enc.npz"
    assert _cli(capsys, "export", run, "--out", out)[0] == 0
    assert load_file(out, TINY)[0].enc_layers == 1
    planner = OnboardPlanner.from_file(out, seed=0)
    assert len(planner.policy.encoder.layers) == 1
    card = out.with_suffix(".md").read_text()
    assert "--teacher-steps 5 --encoder-layers 1 --data" in card and "distill_features" not in card
    assert "its encoder trained" in card and "its 1 encoder layer started as the teacher's layer 0 of 2" in card

    with pytest.raises(DareError, match="distill_features must be positive"):
        train("test", [tiny_corpus], [RunSpec(tmp_path / "frozen", 0, 1e-3)], steps=STEPS,
              overrides={**FAST, "enc_layers": 1, "distill_features": 0.0}, progress=False, teacher=str(teacher))
    rc, err = _cli(capsys, "distill", teacher, "--data", tiny_corpus, "--out", tmp_path / "more", "--config", "test",
                   "--encoder-layers", "3")
    assert rc != 0 and "Traceback" not in err and "--encoder-layers 3" in err
