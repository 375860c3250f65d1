"""ARiADNE (discrete SAC) training runs: exact resume, interrupts, the command line, export, sweeps.

Apart from tests/test_rl.py (observation, reward, replay, SAC update, planner) so that the two
halves of the RL tests run side by side in ``make test`` (tests/run_suite.py).
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dare_jax.core.errors import DareError
from dare_jax.rl.config import rl_preset

RC = rl_preset("test")
CFG = RC.env_config()


def _leaves(tree):
    return [np.asarray(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
            for x in jax.tree_util.tree_leaves(tree)]


# ---- the training loop -----------------------------------------------------------------------

# Every run of this file trains on the maps after the first (skip_maps 1, as evaluation
# maps are kept out): one map pool shape, so one compile of the training iteration.
SKIP = 1


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """``train-rl`` from the command line: 2 iterations of seed 3 without the first map (the
    evaluation maps can stay out); the sweep test compares its seed-3 run with this one."""
    from dare_jax import cli

    out = tmp_path_factory.mktemp("rl") / "cli"
    assert cli.main(["train-rl", "--out", str(out), "--config", "test", "--steps", "2",
                     "--seed", "3", "--skip-maps", str(SKIP)]) == 0
    return out


@pytest.mark.slow  # three RL training sessions and the CLI: ~2.5 min
def test_train_rl_resume_is_exact_and_cli_works(tmp_path, monkeypatch, cli_run):
    from dare_jax import cli
    from dare_jax.rl.loop import abstract_state, manager, train_rl
    from dare_jax.runs import checkpoints as ckpt

    full, cut = tmp_path / "full", tmp_path / "cut"
    train_rl("test", full, 6, seed=3, skip_maps=SKIP, progress=False)
    train_rl("test", cut, 6, seed=3, skip_maps=SKIP, stop_at=3, progress=False)
    with pytest.raises(DareError, match="--resume"):
        train_rl("test", cut, 6, seed=3, skip_maps=SKIP, progress=False)
    with pytest.raises(DareError, match="another seed"):
        train_rl("test", cut, 6, seed=4, skip_maps=SKIP, resume=True, progress=False)
    with pytest.raises(DareError, match="unknown RL config"):
        train_rl("nope", tmp_path / "x", 2, progress=False)
    with pytest.raises(DareError, match="bogus"):
        train_rl("test", tmp_path / "x", 2, overrides={"bogus": 1}, progress=False)
    res = train_rl("test", cut, 6, seed=3, skip_maps=SKIP, resume=True, progress=False)
    assert res["step"] == 6 and res["updates"] == 6
    # Ctrl-C / SIGTERM after iteration 5 (checkpoints every 2) saves iteration 5
    import dare_jax.rl.loop as rl_loop

    real = rl_loop.make_iteration

    def interrupted_after_5(rc, cfg):
        it, calls = real(rc, cfg), [0]

        def step(*a):
            if calls[0] == 5:
                raise KeyboardInterrupt
            calls[0] += 1
            return it(*a)
        return step

    killed = tmp_path / "killed"
    with monkeypatch.context() as mp:
        mp.setattr(rl_loop, "make_iteration", interrupted_after_5)
        with pytest.raises(KeyboardInterrupt):
            train_rl("test", killed, 6, seed=3, skip_maps=SKIP, progress=False)
    assert manager(killed).latest_step() == 5
    assert train_rl("test", killed, 6, seed=3, skip_maps=SKIP, resume=True, progress=False)["step"] == 6
    a = ckpt.restore(manager(full), abstract_state(RC, CFG))
    for run in (cut, killed):
        b = ckpt.restore(manager(run), abstract_state(RC, CFG))
        assert int(a.step) == int(b.step) == 6
        for x, y in zip(_leaves(a), _leaves(b)):
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    assert int(a.replay.size) == min(6 * RC.n_envs * RC.collect_steps, RC.replay_size)
    assert int(a.sac.updates) == 6  # warm-up (4 transitions) is over after the first collection
    cfgj = json.loads((full / "config.json").read_text())
    assert cfgj["kind"] == "ariadne" and cfgj["rl"] == RC.to_dict() and cfgj["seed"] == 3
    recs = [json.loads(line) for line in (full / "metrics.jsonl").read_text().splitlines()]
    assert recs and all(r["env_steps_per_s"] > 0 for r in recs)
    assert recs[-1]["env_steps"] == 6 * RC.n_envs * RC.collect_steps
    # the resumed session went on from iteration 3 (it did not start again from scratch)
    steps = [json.loads(line)["step"] for line in (cut / "metrics.jsonl").read_text().splitlines()]
    assert steps == [2, 3, 4, 6], steps
    # the command line (the cli_run fixture), and the planner loading the run's weights
    assert (cli_run / "metrics.jsonl").is_file()
    assert json.loads((cli_run / "config.json").read_text())["skip_maps"] == 1
    with pytest.raises(DareError, match="another skip_maps"):
        train_rl("test", cli_run, 4, seed=3, resume=True, progress=False)
    with pytest.raises(DareError, match="leaves none of the 4 maps"):
        train_rl("test", tmp_path / "y", 2, skip_maps=4, progress=False)
    assert cli.main(["export-rl", str(cli_run), "--out", str(tmp_path / "cli.npz")]) == 0
    assert "--skip-maps 1 " in (tmp_path / "cli.md").read_text()
    from dare_jax.evaluation.registry import get_planner

    pl = get_planner("ariadne", CFG, weights=str(full))
    assert pl.uses_params and pl.params is not None
    np.testing.assert_array_equal(np.asarray(pl.params["pointer_key"]["kernel"]),
                                  np.asarray(a.sac.policy["pointer_key"]["kernel"]))
    # export-rl: the policy as a weight file with a card; the planner loads it; DARE refuses it
    w = tmp_path / "ariadne.npz"
    assert cli.main(["export-rl", str(full), "--out", str(w)]) == 0
    pf = get_planner("ariadne", CFG, weights=str(w))
    for x, y in zip(_leaves(pl.params), _leaves(pf.params)):
        np.testing.assert_array_equal(x, y)
    card = w.with_suffix(".md").read_text()
    assert "iteration 6" in card and "dare-jax train-rl --out" in card and f"environment steps | {6 * RC.n_envs * RC.collect_steps} " in card
    assert "environment steps/s with the updates" in card and "--set" not in card
    with pytest.raises(DareError, match=r"holds ARiADNE weights, not DARE's \(planner 'ariadne' runs them\)"):
        get_planner("dare", CFG, weights=str(w))
    from dare_jax.onboard.planner import OnboardPlanner, OnboardWeightsError

    with pytest.raises(OnboardWeightsError, match="^these are ARiADNE weights; the onboard planner runs DARE's$"):
        OnboardPlanner.from_file(w)
    from dare_jax.core.weights import write_weights
    from dare_jax.rl.export import load_policy_file

    other = write_weights(tmp_path / "other.npz", {"a": np.zeros(1)}, {"d_model": 1}, CFG.to_dict(), {"kind": "none"})
    with pytest.raises(DareError, match="not an ARiADNE"):
        load_policy_file(str(other))


def test_card_reproduce_line_names_the_overrides():
    from dare_jax.rl.export import _overrides

    run = {"preset": "test", "rl": RC.to_dict()}
    assert _overrides(run) == ""
    changed = dict(run, rl=dict(RC.to_dict(), n_envs=7, allow_stay=True))
    assert _overrides(changed) == " --set n_envs=7 allow_stay=true"
    assert _overrides({"preset": "gone", "rl": {}}) == ""


def test_sweep_of_train_rl_runs_resumes_and_equals_runs_alone(tmp_path, cli_run):
    """``"kind": "ariadne"`` sweep files train ``train-rl`` runs in turn: each run is the
    same as that run trained alone, a rerun trains nothing again, summary.md ranks them."""
    from dare_jax import cli
    from dare_jax.rl.loop import abstract_state, manager
    from dare_jax.runs import checkpoints as ckpt

    spec = {"kind": "ariadne", "config": "test", "steps": 2, "out": str(tmp_path / "sw"), "skip_maps": SKIP,
            "grid": {"seed": [3, 4]}}
    f = tmp_path / "sweep.json"
    f.write_text(json.dumps(spec))
    assert cli.main(["sweep", str(f)]) == 0
    rows = json.loads((tmp_path / "sw" / "summary.json").read_text())
    assert [r["seed"] for r in rows] == [3, 4] and all(r["step"] == 2 for r in rows)
    assert "success_rate" in (tmp_path / "sw" / "summary.md").read_text()
    run3 = tmp_path / "sw" / "seed=3"
    assert json.loads((run3 / "config.json").read_text())["skip_maps"] == 1
    lines = len((run3 / "metrics.jsonl").read_text().splitlines())
    assert cli.main(["sweep", str(f)]) == 0  # resumes: nothing left to train
    assert len((run3 / "metrics.jsonl").read_text().splitlines()) == lines
    # the same run trained alone: cli_run (seed 3, 2 iterations, skip_maps 1)
    assert json.loads((cli_run / "config.json").read_text()) == json.loads((run3 / "config.json").read_text())
    a = ckpt.restore(manager(run3), abstract_state(RC, CFG))
    b = ckpt.restore(manager(cli_run), abstract_state(RC, CFG))
    assert int(b.step) == 2
    for x, y in zip(_leaves(a), _leaves(b)):
        np.testing.assert_array_equal(x, y)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({k: v for k, v in spec.items() if k != "steps"}))
    from dare_jax.rl.sweep import run_rl_sweep
    from dare_jax.runs.sweep import load_sweep

    with pytest.raises(DareError, match="needs 'steps'"):
        run_rl_sweep(load_sweep(bad), tmp_path / "bad", progress=False)


def test_a_failed_start_leaves_no_run_and_json_has_no_nan(tmp_path, capsys):
    """A train-rl whose set-up fails (here: no such maps) writes no config.json, so the same
    folder takes the corrected command without --resume; what the commands print as JSON
    holds null where a value is not a number."""
    import json

    from dare_jax import cli
    from dare_jax.core.jsonsafe import finite_or_none

    out = tmp_path / "rl"
    assert cli.main(["train-rl", "--out", str(out), "--config", "test", "--steps", "2",
                     "--maps", str(tmp_path / "no_such_maps")]) == 1
    assert "no_such_maps" in capsys.readouterr().err and not (out / "config.json").exists()
    line = json.dumps(finite_or_none({"success_rate": float("nan"), "last": {"m": [float("inf"), 2.0]}, "step": 3}))
    assert json.loads(line) == {"success_rate": None, "last": {"m": [None, 2.0]}, "step": 3} and "NaN" not in line
