"""The command line: every bad input gives one clear error line and a non-zero exit."""

from __future__ import annotations

import functools
import json
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from dare_jax.cli import main
from dare_jax.maps.io import MapError, render_image, validate_maps


def run(capsys, *argv):
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def _png(path, arr):
    Image.fromarray(np.asarray(arr, np.uint8), mode="L").save(path)
    return path


def test_maps_info_real(capsys, dare_maps_dir):
    rc, out, _ = run(capsys, "maps", "info", str(dare_maps_dir / "1.png"), "--json")
    assert rc == 0
    info = json.loads(out)
    assert info["map"] == "1.png" and info["shape"] == [250, 250]
    assert info["start_cell"] == [160, 150]
    assert 0.3 < info["free_fraction"] < 0.5 and info["free_cells"] == round(info["free_fraction"] * 62500)


@pytest.mark.parametrize("case", ["missing", "not_png", "wrong_size", "no_start", "empty_dir", "jpeg"])
def test_maps_info_errors(capsys, tmp_path, case):
    if case == "missing":
        target = tmp_path / "nope.png"
        expect = "no such file"
    elif case == "not_png":
        target = tmp_path / "fake.png"
        target.write_text("hello")
        expect = "not a PNG"
    elif case == "jpeg":
        target = tmp_path / "photo.png"
        Image.fromarray(np.full((500, 500), 195, np.uint8)).save(target, format="JPEG")
        expect = "not a PNG"
    elif case == "wrong_size":
        target = _png(tmp_path / "small.png", np.full((100, 120), 195))
        expect = "wrong size"
    elif case == "no_start":
        img = np.full((500, 500), 127, np.uint8)
        img[100:300, 100:300] = 195
        target = _png(tmp_path / "nostart.png", img)
        expect = "no start cell"
    else:
        target = tmp_path / "empty"
        target.mkdir()
        expect = "holds no .png"
    rc, out, err = run(capsys, "maps", "info", str(target), "--json")
    assert rc != 0 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0] and str(target) in lines[0], err


def test_start_not_free_refused():
    free = np.ones((1, 20, 20), bool)
    free[0, 5, 7] = False
    with pytest.raises(MapError, match=r"start cell \(7, 5\) is not free"):
        validate_maps(free, np.array([[7, 5]]), ["m.png"])
    with pytest.raises(MapError, match="outside"):
        validate_maps(free, np.array([[70, 5]]))


def test_maps_generate_roundtrip(capsys, tmp_path):
    rc, out, err = run(capsys, "maps", "generate", "--n", "3", "--seed", "1", "--out", str(tmp_path))
    assert rc == 0, err
    rc, out, _ = run(capsys, "maps", "info", str(tmp_path), "--json")
    rows = [json.loads(l) for l in out.strip().splitlines()]
    assert [r["map"] for r in rows] == ["0.png", "1.png", "2.png"]
    assert all(0.35 <= r["free_fraction"] <= 0.5 for r in rows)
    # same seed, same maps
    other = tmp_path / "again"
    assert run(capsys, "maps", "generate", "--n", "3", "--seed", "1", "--out", str(other))[0] == 0
    for i in range(3):
        assert (np.asarray(Image.open(tmp_path / f"{i}.png")) == np.asarray(Image.open(other / f"{i}.png"))).all()


def test_unknown_command_and_planner(capsys, tmp_path):
    rc, _, err = run(capsys, "frobnicate")
    assert rc == 2 and "unknown command" in err
    rc, _, err = run(capsys, "evaluate", "--planners", "nearest,bogus", "--maps", "generated:2:0",
                     "--out", str(tmp_path))
    assert rc == 1 and "unknown planner 'bogus'" in err and len(err.strip().splitlines()) == 1



@pytest.mark.parametrize("argv, says", [
    (["evaluate", "--max-step", "5"], "--max-step is not a flag of dare-jax evaluate (did you mean --max-steps?)"),
    (["bench", "train", "--bogus"], "--bogus is not a flag of dare-jax bench train (`dare-jax bench train --help`"),
    (["evaluate", "--max-steps", "abc"], "--max-steps 'abc' is not a whole number"),
    (["demos", "--episodes", "2.5"], "--episodes '2.5' is not a whole number"),
    (["evaluate", "--temperature", "warm"], "--temperature 'warm' is not a number"),
    (["train", "--config", "huge"], "--config 'huge' is not one of paper, cpu, test"),
    (["evaluate", "--gif", "3"], "--gif is a switch and takes no value (got '3')"),
    (["evaluate", "--no-gif=3"], "--no-gif is a switch and takes no value (got '3')"),
    (["evaluate", "--out"], "--out needs a value"),
    (["export"], "dare-jax export needs PATH"),
    (["maps", "info"], "dare-jax maps info needs PATH"),
    (["export", "a", "b"], "dare-jax export takes no argument 'b'"),
    (["demos", "inf"], "dare-jax demos takes no argument 'inf'; its sub-commands: dare-jax demos info"),
    (["train", "--dta", "corpus"], "--dta is not a flag of dare-jax train (did you mean --data?)"),
    (["maps", "info", "--jsn"], "--jsn is not a flag of dare-jax maps info (did you mean --json?)"),
    (["train", "--data", "c", "--out", "r", "--seed", "-1", "--bogus"], "--bogus is not a flag of dare-jax train"),
    (["maps"], "dare-jax maps needs a command: generate, info"),
    (["maps", "nope"], "'nope' is not a command of dare-jax maps; choose from generate, info"),
])
def test_a_command_line_the_parser_rejects_is_one_line(capsys, argv, says):
    """A mistyped flag, a value of the wrong type or outside the choices, a missing argument:
    one line naming it, exit status 2, and the command does not start."""
    rc, out, err = run(capsys, *argv)
    assert rc == 2 and out == ""
    assert err.startswith(f"dare-jax: error: {says}") and len(err.strip().splitlines()) == 1, err


def test_the_flags_a_mistyped_one_is_matched_against_are_the_commands(capsys):
    """The flags a mistyped one is matched against are those the command's help lists."""
    import re

    from dare_jax.cli.commands import COMMANDS
    from dare_jax.cli.parse_errors import flags_of

    for c in COMMANDS:
        with pytest.raises(SystemExit):
            main([*c.words.split(), "--help"])
        # the flag column of the options table (boxed on a terminal, plain here)
        rows = [m.group(1) for m in re.finditer(r"^(?:│ |  )(-\S.*?)(?: {2,}|│|$)", capsys.readouterr().out, re.M)]
        shown = {f for row in rows for f in re.findall(r"--[a-z][a-z0-9-]*", row)} - {"--help"}
        flags, switches = flags_of(c.run)
        assert set(flags) == shown, (c.words, set(flags) ^ shown)
        assert switches <= shown and all(f"--no-{s[2:]}" in switches for s in switches if not s.startswith("--no-"))
    flags, switches = flags_of({c.words: c for c in COMMANDS}["evaluate"].run)
    assert switches == {"--gif", "--no-gif", "--resume", "--no-resume"}



EXPECTED_COMMANDS = {
    "maps generate", "maps info",
    "bench env", "bench planners", "bench expert", "bench rl", "bench onboard", "bench train", "bench infer",
    "demos", "demos info", "train", "distill", "sweep", "export", "train-rl", "export-rl", "evaluate", "demo",
    "export-onboard", "onboard replay",
}


def test_command_table_is_the_help(capsys):
    """One table names every command; ``dare-jax --help`` lists each with its summary."""
    from dare_jax.cli.commands import COMMANDS

    assert sorted(c.words for c in COMMANDS) == sorted(EXPECTED_COMMANDS)
    rc, out, _ = run(capsys, "--help")
    assert rc == 0
    assert out.splitlines()[0] == ("usage: dare-jax {bench,maps,onboard,demo,demos,distill,evaluate,export,"
                                   "export-onboard,export-rl,sweep,train,train-rl} ...")
    assert out.splitlines()[1] == "       dare-jax --version"
    listed = {line[:19].strip(): line[19:] for line in out.splitlines()[3:]}
    assert set(listed) == EXPECTED_COMMANDS
    assert all(listed[c.words] == c.summary and c.summary for c in COMMANDS)
    rc, out, _ = run(capsys)
    assert rc == 2 and "bench onboard" in out
    from dare_jax import __version__

    assert run(capsys, "--version")[:2] == (0, f"dare-jax {__version__}\n")


def test_broken_command_module_is_an_import_error():
    """A command module that fails to import fails the command line, instead of dropping its commands."""
    import subprocess
    import sys

    # None in sys.modules: importing dare_jax.cli.train raises ModuleNotFoundError, an ImportError
    code = ("import sys; sys.modules['dare_jax.cli.train'] = None\n"
            "from dare_jax.cli import main\n"
            "sys.exit(main(['--help']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "ModuleNotFoundError" in proc.stderr and "dare_jax.cli.train" in proc.stderr, proc.stderr


def test_main_sets_up_jax_once_before_the_command(monkeypatch, capsys):
    """main() runs a command's ``prepare``, then the compilation cache (for JAX commands), then the
    command; help requests and light commands set nothing up."""
    import dare_jax.runs.runtime as runtime
    from dare_jax.cli import commands
    from dare_jax.cli.commands import Command

    calls = []
    monkeypatch.setattr(runtime, "enable_compilation_cache", lambda: calls.append("cache"))

    def probe(n: int = 1) -> None:
        """A JAX command."""
        calls.append(f"run {n}")

    def light() -> None:
        """A command without JAX."""
        calls.append("light")

    monkeypatch.setattr(commands, "COMMANDS", commands.COMMANDS + (
        Command("probe", probe, prepare=lambda: calls.append("prepare")),
        Command("light", light, group="probe", jax=False),
        Command("heavy", probe, group="probes")))
    assert main(["probe", "--n", "3"]) == 0 and calls == ["prepare", "cache", "run 3"]
    calls.clear()
    assert main(["probe", "light"]) == 0 and calls == ["light"]
    calls.clear()
    assert main(["probes", "heavy"]) == 0 and calls == ["cache", "run 1"]
    calls.clear()
    with pytest.raises(SystemExit):
        main(["probe", "--help"])
    assert calls == []
    capsys.readouterr()


def test_render_image_refuses_unencodable_start():
    free = np.ones((250, 250), bool)
    with pytest.raises(MapError):
        render_image(free, np.array([3, 100]))


def test_train_export_cli(capsys, tiny_corpus, tmp_path):
    # one training run: --set overrides preset fields and the run folder records them. Its train
    # config is tests/test_train.py's (AUG, 8 steps), so the suite's compilation cache holds its step
    x0 = tmp_path / "x0"
    args = ["train", "--data", str(tiny_corpus), "--out", str(x0), "--config", "test", "--steps", "8",
            "--stop-at", "4", "--batch", "4", "--rollout-every", "0", "--set", "val_every=4", "ckpt_every=4",
            "log_every=2", "val_batches=1", "augment=true"]
    rc, out, err = run(capsys, *args)
    assert rc == 0, err
    res = json.loads(out.strip().splitlines()[-1])
    assert res["step"] == 4 and 0.0 <= res["val_hop_acc"] <= 1.0
    conf = json.loads((x0 / "config.json").read_text())
    assert conf["train"]["augment"] is True and conf["train"]["val_every"] == 4
    rc, out, err = run(capsys, *args)  # the same RUN again without --resume
    assert rc == 1 and "already holds this run" in err and len(err.strip().splitlines()) == 1
    rc, out, err = run(capsys, "export", str(x0), "--out", str(tmp_path / "x0.npz"))
    assert rc == 0, err
    assert json.loads(out)["step"] == 4 and (tmp_path / "x0.npz").is_file()
    rc, _, err = run(capsys, "export", str(tmp_path / "nothing"), "--out", str(tmp_path / "x.npz"))
    assert rc == 1 and "not a training run folder" in err
    rc, _, err = run(capsys, "evaluate", "--planners", "dare", "--maps", "generated:1:0", "--weights", "ariadne=x")
    assert rc == 1 and "not in --planners" in err
    card = (tmp_path / "x0.md").read_text()  # the card's command remakes this run
    assert "--steps 8 --batch 4 --set" in card and "augment=true" in card and "val_every=4" in card
    assert "open-loop hop accuracy" in card
    # the sampler defaults travel with the file and its card's export command
    rc, out, err = run(capsys, "export", str(x0), "--out", str(tmp_path / "x0t.npz"), "--votes", "3",
                       "--temperature", "0.5", "--hot-after", "3")
    assert rc == 0, err
    card = (tmp_path / "x0t.md").read_text()
    assert "--votes 3 --temperature 0.5 --hot-after 3" in card and "3rd visit" in card
    rc, _, err = run(capsys, "export", str(x0), "--out", str(tmp_path / "x0b.npz"), "--temperature", "-1")
    assert rc == 1 and "temperature" in err
    rc, _, err = run(capsys, "train", "--data", str(tiny_corpus), "--out", str(tmp_path / "bad"), "--config", "test",
                     "--steps", "2", "--set", "nosuch=1")
    assert rc == 1 and "nosuch" in err
    # a value of the wrong type is named at once (not a comparison failing inside the config)
    for item, want in [("lr=abc", "TrainConfig.lr must be a finite number, got 'abc'"),
                       ("lr=NaN", "TrainConfig.lr must be a finite number, got nan"),
                       ("augment=1", "TrainConfig.augment must be true or false, got 1"),
                       ("enc_layers=2.5", "ModelConfig.enc_layers must be a whole number, got 2.5"),
                       ("prediction=3", "ModelConfig.prediction must be a string, got 3")]:
        rc, _, err = run(capsys, "train", "--data", str(tiny_corpus), "--out", str(tmp_path / "bad"), "--config",
                         "test", "--steps", "2", "--set", item)
        assert rc == 1 and err.strip().splitlines() == [f"dare-jax: error: {want}"], (item, err)
    # a start refused for its --init file leaves no run folder to block the corrected command
    junk = tmp_path / "junk.npz"
    junk.write_text("not weights")
    rc, _, err = run(capsys, "train", "--data", str(tiny_corpus), "--out", str(tmp_path / "bad_init"), "--config",
                     "test", "--steps", "2", "--init", str(junk))
    assert rc == 1 and "not a whole zip archive" in err and not (tmp_path / "bad_init").exists()


def test_card_remakes_the_corpus_commands():
    """The model card's Reproduce block rebuilds each corpus's demos command from its meta."""
    from dare_jax.runs.card import _demos_command

    part = {"producer": "dare_jax.data.demos", "maps": "M", "skip_maps": 100, "episodes": 4000, "seed": 0,
            "max_steps": 256, "random_start": True, "shard": "0/4"}
    assert _demos_command("c/p0", part) == ("dare-jax demos --maps M --skip-maps 100 --episodes 4000 --seed 0 "
                                            "--max-steps 256 --batch 16 --shard 0/4 --out c/p0")
    assert "--batch 1 " in _demos_command("c/p0", {**part, "batch": 1})
    dag = {**part, "episodes": 320, "seed": 1, "first_episode": 100000, "takeover": "w.npz", "takeover_max": 96}
    merged = {"merged": [{"corpus": "d.parts/part-0", "meta": {**dag, "shard": "0/2"}},
                         {"corpus": "d.parts/part-1", "meta": {**dag, "shard": "1/2"}}]}
    cmd = _demos_command("d", merged)
    assert "--first-episode 100000 --takeover w.npz --takeover-max 96 --workers 2 --out d" in cmd
    assert "--shard" not in cmd
    assert _demos_command("x", {"producer": "tests"}).startswith("# x: written by tests")


def test_card_evaluation_section(tmp_path):
    """The card's Evaluation block: evaluate's table.md verbatim when beside results.json (the maps
    line once); a results.json without its table.md is refused by name."""
    from dare_jax.core.errors import DareError
    from dare_jax.runs.card import evaluation_section

    res = {"config": {"maps": "M", "n_maps": 2, "seed": 0, "max_steps": 256},
           "planners": {n: {"mean_m": m, "std_m": 94.9, "success_rate": 1.0, "mean_steps": 82.93,
                            "episodes": [{"distance_m": m - 1}, {"distance_m": m + 1}]}
                        for n, m in (("optimal", 500.0), ("tare", 550.0), ("dare", 601.25))}}
    (tmp_path / "results.json").write_text(json.dumps(res))
    assert evaluation_section(None) == [] and evaluation_section(tmp_path / "nope.json") == []
    with pytest.raises(DareError, match="no table.md beside it"):
        evaluation_section(tmp_path / "results.json")
    (tmp_path / "table.md").write_text("Maps: `M` (2 maps), step cap 256, seed 0.\n\n| planner |\n|---|\n| dare |\n\n")
    text = "\n".join(evaluation_section(tmp_path / "results.json"))
    assert text.count("Maps:") == 1 and "| dare |" in text and "601" not in text


def test_compilation_cache_env(tmp_path, monkeypatch):
    """DARE_JAX_CACHE=on is the default folder (not a folder named "on"); =off turns the cache off."""
    import jax

    from dare_jax.runs.runtime import enable_compilation_cache

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    enabled, folder = jax.config.jax_enable_compilation_cache, jax.config.jax_compilation_cache_dir
    try:
        monkeypatch.setenv("DARE_JAX_CACHE", "on")
        assert enable_compilation_cache() == tmp_path / "home" / ".cache" / "dare-jax" / "xla"
        assert not (tmp_path / "on").exists()
        monkeypatch.setenv("DARE_JAX_CACHE", str(tmp_path / "c"))
        assert enable_compilation_cache() == tmp_path / "c" and (tmp_path / "c").is_dir()
        monkeypatch.setenv("DARE_JAX_CACHE", "off")
        assert enable_compilation_cache() is None and not jax.config.jax_enable_compilation_cache
    finally:  # the suite's own cache setting (conftest) for the tests after this one
        jax.config.update("jax_enable_compilation_cache", enabled)
        jax.config.update("jax_compilation_cache_dir", folder)


def test_every_numeric_flag_has_a_range():
    from dare_jax.cli.commands import COMMANDS
    from dare_jax.cli.flags import RANGES, numeric_params

    missing = {c.words: [n for n in numeric_params(c.run) if n not in RANGES] for c in COMMANDS}
    assert not {k: v for k, v in missing.items() if v}, missing
    assert numeric_params(COMMANDS[0].run)  # the walk sees numbers (maps generate --n)


@pytest.mark.parametrize("argv, flag", [
    (("evaluate", "--limit", "0"), "--limit must be >= 1, got 0"),
    (("evaluate", "--limit", "-1"), "--limit must be >= 1, got -1"),
    (("maps", "info", "MAPS", "--limit", "-1"), "--limit must be >= 1, got -1"),
    (("evaluate", "--batch", "0"), "--batch must be >= 1"),
    (("evaluate", "--batch", "-2"), "--batch must be >= 1"),
    (("evaluate", "--max-steps", "99999999999"), "--max-steps must be <= 10000"),
    (("evaluate", "--temperature", "nan"), "--temperature must be a finite number"),
    (("demos", "--batch", "0", "--out", "CORPUS"), "--batch must be >= 1"),
    (("demos", "--max-steps", "0", "--out", "CORPUS"), "--max-steps must be >= 1"),
    (("demos", "--limit", "0", "--out", "CORPUS"), "--limit must be >= 1"),
    (("demos", "--limit-maps", "0", "--out", "CORPUS"), "--limit must be >= 1"),
    (("train", "--data", "CORPUS", "--out", "RUN", "--lr", "0"), "--lr must be > 0"),
    (("bench", "env", "--batch", "64", "0"), "--batch must be >= 1, got 0"),
    (("export", "RUN", "--votes", "0"), "--votes must be >= 1"),
    (("maps", "generate", "--n", "0"), "--n must be >= 1"),
])
def test_numeric_flags_out_of_range_are_one_line(capsys, tmp_path, dare_maps_dir, argv, flag):
    """Every out-of-range number stops the command before it does anything, with one line."""
    subst = {"MAPS": str(dare_maps_dir), "CORPUS": str(tmp_path / "corpus"), "RUN": str(tmp_path / "run")}
    rc, out, err = run(capsys, *[subst.get(a, a) for a in argv])
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1 and lines[0].startswith(f"dare-jax: error: {flag}"), err
    assert not (tmp_path / "corpus").exists() and not (tmp_path / "run").exists()  # nothing written


@pytest.mark.parametrize("argv, want", [
    (("evaluate", "--out", "FILE"), "--out FILE is a file, not a folder"),
    (("demo", "--out", "FILE"), "--out FILE is a file, not a folder"),
    (("demos", "--out", "FILE"), "--out FILE is a file, not a folder"),
    (("maps", "generate", "--out", "FILE"), "--out FILE is a file, not a folder"),
    (("train", "--data", "CORPUS", "--out", "FILE"), "--out FILE is a file, not a folder"),
    (("distill", "TEACHER", "--data", "CORPUS", "--out", "FILE"), "--out FILE is a file, not a folder"),
    (("sweep", "SWEEP", "--out", "FILE"), "--out FILE is a file, not a folder"),
    (("train-rl", "--out", "FILE"), "--out FILE is a file, not a folder"),
    (("export-onboard", "TEACHER", "--out", "FILE"), "--out FILE is a file, not a folder"),
    (("evaluate", "--out", "FILE/sub"), "--out FILE/sub: FILE is a file, not a folder"),
    (("export", "RUN", "--out", "DIR"), "--out DIR is a folder; it names the file to write"),
    (("export-rl", "RUN", "--out", "DIR"), "--out DIR is a folder; it names the file to write"),
])
def test_an_out_of_the_wrong_kind_is_one_line(capsys, tmp_path, argv, want):
    """An --out that cannot be written (a file where a folder goes, a folder where a file
    goes, a file among its parents) stops the command before it runs, in one line; the file
    there is left as it was."""
    (tmp_path / "file").write_text("keep")
    (tmp_path / "dir").mkdir()
    subst = {"FILE": str(tmp_path / "file"), "FILE/sub": str(tmp_path / "file" / "sub"), "DIR": str(tmp_path / "dir"),
             "CORPUS": str(tmp_path / "corpus"), "TEACHER": str(tmp_path / "t.npz"), "RUN": str(tmp_path / "run"),
             "SWEEP": str(tmp_path / "s.json")}
    rc, _, err = run(capsys, *[subst.get(a, a) for a in argv])
    for k in ("FILE/sub", "FILE", "DIR"):
        want = want.replace(k, subst[k])
    assert rc == 1 and err.strip().splitlines() == [f"dare-jax: error: {want}"], err
    assert (tmp_path / "file").read_text() == "keep" and not any((tmp_path / "dir").iterdir())


def test_every_command_that_runs_episodes_caps_them_at_the_same_step():
    import inspect

    from dare_jax.cli.commands import COMMANDS
    from dare_jax.core.config import STEP_CAP

    caps = {c.words: inspect.signature(c.run).parameters["max_steps"].default
            for c in COMMANDS if "max_steps" in inspect.signature(c.run).parameters}
    assert {"evaluate", "demos", "bench planners", "bench expert"} <= set(caps)
    assert set(caps.values()) == {STEP_CAP} == {256}, caps


def test_weights_per_planner():
    from dare_jax.cli.evaluate import weights_by_planner as w
    from dare_jax.core.errors import DareError

    both = ["tare", "dare", "ariadne"]
    assert w(("dare=a.npz", "ariadne=runs/rl"), both) == {"dare": "a.npz", "ariadne": "runs/rl"}
    assert w((), both) == {}  # both run their shipped files
    assert w(("runs/x=1",), ["dare"]) == {"dare": "runs/x=1"}  # a bare path may hold "="
    assert w(("a.npz",), ["nearest", "ariadne"]) == {"ariadne": "a.npz"}
    for items, planners, msg in ((("a.npz",), both, "two learned"), (("a.npz",), ["tare"], "no learned"),
                                 (("dare=a", "dare=b"), both, "twice"), (("tare=a",), both, "not a learned"),
                                 (("dare=a",), ["ariadne"], "not in --planners")):
        with pytest.raises(DareError, match=msg):
            w(items, planners)


def test_learned_planners_default_to_the_shipped_weights():
    from dare_jax.core.config import EnvConfig
    from dare_jax.core.shipped import shipped_weights
    from dare_jax.evaluation.registry import get_planner

    cfg = EnvConfig()
    assert get_planner("dare", cfg).description == get_planner("dare", cfg, weights=str(shipped_weights("dare"))).description
    assert get_planner("ariadne", cfg).description


@pytest.mark.parametrize("delay", [0.0, pytest.param(4.0, marks=pytest.mark.slow)])
def test_sigterm_at_any_time_exits_130_saying_so(tiny_corpus, tmp_path, delay):
    """A scheduler's stop (SIGTERM) during the imports (delay 0) or the set-up and first compile
    (delay 4 s) of a long command exits 130 with "interrupted", as one during training does.
    The second is slow: a signal in a compile is handled once the compile returns (minutes)."""
    import signal
    import subprocess
    import sys
    import time

    def catches_sigterm(pid: int) -> bool:  # the process has its handler (Linux: SigCgt bit 15)
        status = Path(f"/proc/{pid}/status").read_text()
        mask = int(next(line.split()[1] for line in status.splitlines() if line.startswith("SigCgt")), 16)
        return bool(mask & (1 << (signal.SIGTERM - 1)))

    p = subprocess.Popen([sys.executable, "-m", "dare_jax", "train", "--data", str(tiny_corpus), "--out",
                          str(tmp_path / f"run{delay}"), "--config", "test", "--steps", "100000"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not catches_sigterm(p.pid):
        assert time.monotonic() - t0 < 60 and p.poll() is None
        time.sleep(0.01)
    time.sleep(delay)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 130 and "interrupted" in err, (delay, p.returncode, err[-2000:])


def test_a_stop_inside_an_import_is_raised_once_the_import_returns(tmp_path, monkeypatch):
    """The SIGTERM / Ctrl-C handler does not raise inside an import (a half-imported extension
    module crashed the process); the stop is noted and SIGALRM raises it after the import."""
    import importlib
    import signal
    import sys
    import time

    from dare_jax.core import stop

    (tmp_path / "interrupted_mod.py").write_text(
        "import sys\nfrom dare_jax.core import stop\nstop.interrupt(15, sys._getframe())\nDONE = True\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    old = signal.getsignal(signal.SIGALRM)
    try:
        mod = importlib.import_module("interrupted_mod")  # no KeyboardInterrupt inside the import
        assert mod.DONE and stop.stop_requested()
        with pytest.raises(KeyboardInterrupt):
            t0 = time.monotonic()
            while time.monotonic() - t0 < 5:
                time.sleep(0.01)
        with pytest.raises(KeyboardInterrupt):  # outside an import it raises at once
            stop.interrupt(15, sys._getframe())
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        stop._STOP.clear()
        sys.modules.pop("interrupted_mod", None)


def test_tcmalloc_preload_environment():
    """Where tcmalloc is found, the command re-executes on it once; never when already on an
    allocator, when told DARE_JAX_MALLOC=system, or when none is installed; a bad value is refused."""
    from dare_jax.core.errors import DareError
    from dare_jax.runs.runtime import allocator_in_use, preload_environment

    find = {"tcmalloc_minimal": "libtcmalloc_minimal.so.4"}.get
    env = preload_environment({"LD_PRELOAD": "libfoo.so", "PATH": "/bin"}, "system", find)
    assert env["LD_PRELOAD"] == "libtcmalloc_minimal.so.4 libfoo.so" and env["PATH"] == "/bin"
    assert preload_environment(env, "system", find) is None  # re-executed once already
    assert preload_environment({}, "tcmalloc", find) is None and preload_environment({}, "jemalloc", find) is None
    assert preload_environment({"DARE_JAX_MALLOC": "system"}, "system", find) is None
    assert preload_environment({}, "system", lambda name: None) is None
    assert preload_environment({}, "system", {"tcmalloc": "libtcmalloc.so.4"}.get)["LD_PRELOAD"] == "libtcmalloc.so.4"
    with pytest.raises(DareError, match="DARE_JAX_MALLOC='jemalloc': expected tcmalloc or system"):
        preload_environment({"DARE_JAX_MALLOC": "jemalloc"}, "system", find)
    maps = "7f00-7f01 r-xp 0 08:01 1 /usr/lib/x86_64-linux-gnu/libtcmalloc_minimal.so.4.5.10\n"
    assert allocator_in_use(maps) == "tcmalloc" and allocator_in_use("/usr/lib/libc.so.6\n") == "system"


def test_reexec_on_tcmalloc_keeps_the_pid_and_the_command_line():
    """The re-executed process is the same PID running the same command line, on tcmalloc
    where it is installed and on glibc's malloc with DARE_JAX_MALLOC=system."""
    import ctypes.util
    import os
    import subprocess
    import sys

    if not any(ctypes.util.find_library(n) for n in ("tcmalloc_minimal", "tcmalloc")):
        pytest.skip("tcmalloc is not installed here (Debian: libtcmalloc-minimal4)")
    code = ("import os, sys; from dare_jax.runs.runtime import allocator_in_use, reexec_with_tcmalloc; "
            "reexec_with_tcmalloc(); print(os.getpid(), allocator_in_use(), sys.argv[1:])")
    env = {k: v for k, v in os.environ.items() if not k.startswith("DARE_JAX_MALLOC")}
    for choice, expect in ((None, "tcmalloc"), ("system", "system")):
        p = subprocess.Popen([sys.executable, "-c", code, "a", "b"], stdout=subprocess.PIPE, text=True,
                             env=env if choice is None else {**env, "DARE_JAX_MALLOC": choice})
        out, _ = p.communicate(timeout=60)
        assert out.strip().split(None, 2) == [str(p.pid), expect, "['a', 'b']"], out


def _parsed_commands(monkeypatch, out: str) -> list[tuple[str, dict]]:
    """Each ``dare-jax ...`` line of a script's dry run parsed by the CLI with today's flags and
    their ranges, nothing run: (command function, its bound arguments) in order."""
    import inspect
    import shlex

    import dare_jax.cli as cli
    from dare_jax.cli.flags import check

    calls = []

    def recorded(fn):
        def run(*args, **kwargs):
            bound = inspect.signature(fn).bind(*args, **kwargs).arguments
            for name, value in bound.items():
                check(name, value)
            calls.append((fn.__name__, bound))
        return functools.wraps(fn)(run)

    monkeypatch.setattr(cli, "checked", recorded)
    monkeypatch.setattr(cli, "_setup", lambda command: None)
    for line in out.splitlines():
        words = shlex.split(line)
        assert words[0] == "dare-jax" and cli.main(words[1:]) == 0, line
    return calls


RECIPE = Path(__file__).resolve().parents[1] / "experiments" / "recipes" / "dare_cpu.sh"


@pytest.mark.parametrize("smoke", ["", "1"])
def test_recipe_parses_and_makes_its_own_inputs(monkeypatch, capsys, tmp_path, smoke):
    """Every command of the shipped files' recipe parses with today's flags (and their ranges),
    and every file a command reads is made by an earlier command of the recipe (the authors'
    maps are its one outside input); the steps are the corpus, training, DAgger, export and
    distillation, in that order."""
    import subprocess

    out = subprocess.run(["bash", str(RECIPE), str(tmp_path / "r")], capture_output=True, text=True, check=True,
                         env={**os.environ, "DARE_RECIPE_DRY_RUN": "1", "DARE_RECIPE_SMOKE": smoke,
                              "DARE_MAPS_DIR": "maps"}).stdout
    calls = _parsed_commands(monkeypatch, out)
    assert [c[0] for c in calls] == ["demos", "train", "export", "demos", "train", "export", "distill", "export",
                                     "evaluate", "evaluate", "export", "export"]
    made = set()
    for name, args in calls:
        reads = [*args.get("data", ()), args.get("init"), args.get("takeover"), args.get("run"), args.get("teacher"),
                 *(w.split("=", 1)[1] for w in args.get("weights", ())),
                 args["eval_results"].parent if args.get("eval_results") else None]
        for path in filter(None, reads):
            assert str(path) in made, f"{name} reads {path}, which no earlier step makes"
        assert name == "export" or args.get("resume", name == "demos"), f"{name} does not resume"
        made.add(str(args["out"]))
    # the last two exports rewrite the two files' cards: their evaluation and the recipe as their Reproduce
    assert [str(c[1]["out"]) for c in calls[-2:]] == [str(calls[5][1]["out"]), str(calls[7][1]["out"])]
    assert {str(c[1]["reproduce"]) for c in calls[-2:]} == {"reproduce.md"}  # the paths are FOLDER's own
    values = [str(v) for _, args in calls for a in args.values() for v in (a if isinstance(a, (list, tuple)) else [a])]
    assert not [v for v in values if v.startswith(str(tmp_path))], values
    capsys.readouterr()


GPU_RECIPE = RECIPE.parent / "gpu_paper.sh"


@pytest.mark.parametrize("smoke", ["", "1"])
def test_gpu_recipe_parses_and_exports_its_own_run(monkeypatch, capsys, smoke):
    """The GPU recipe's `run` commands parse with today's flags (and their ranges): the train
    step's bench, a training sized to the budget from its samples/s (warm-up, validation and
    checkpoints scaled to it) and the export of that run; a bad verb or a folder that is not
    a corpus gets its usage or one line, and a non-zero exit."""
    import subprocess
    import sys

    env = {**os.environ, "GPU_DRY_RUN": "1", "GPU_SMOKE": smoke, "GPU_SPS": "512", "GPU_TRAIN_S": "100",
           "GPU_PYTHON": sys.executable}
    out = subprocess.run(["bash", str(GPU_RECIPE), "run", "out"], capture_output=True, text=True, check=True,
                         env=env).stdout
    calls = _parsed_commands(monkeypatch, out)
    assert [c[0] for c in calls] == ["train", "train", "export"]  # bench train, train, export
    bench, train, export = (c[1] for c in calls)
    batch = 8 if smoke else 256
    assert bench["batch"] == train["batch"] == batch and train["config"] == ("test" if smoke else "paper")
    assert train["steps"] == 100 * 512 // batch and train["rollout_every"] == 0
    sets = dict(kv.split("=") for kv in train["set"])
    assert sets["warmup_steps"] == str(train["steps"] // 20) and sets["ckpt_every"] == str(train["steps"] // 4)
    assert str(export["run"]) == str(train["out"]) and export["which"] == "latest"
    capsys.readouterr()
    for args, says in ((["foo", "x"], "usage"), (["pack", "nowhere"], "not a corpus folder"),
                       (["unpack", "nowhere", "w.npz"], "no paper.npz.part-")):
        r = subprocess.run(["bash", str(GPU_RECIPE), *args], capture_output=True, text=True, env=env)
        assert r.returncode != 0 and says in r.stderr, (args, r.stderr)


def test_pick_head_with_weights_without_a_hop_head_is_one_line(capsys, tmp_path):
    """``--pick head`` on a file trained without the hop head stops with one line."""
    from dare_jax.core.config import EnvConfig
    from dare_jax.core.model_config import preset
    from dare_jax.model.export import export_params
    from dare_jax.model.policy import fresh_params

    mc, _ = preset("test")
    assert not mc.hop_loss > 0
    w = export_params(fresh_params(mc, EnvConfig(), 0), mc, EnvConfig(), tmp_path / "no-head.npz")
    rc, out, err = run(capsys, "evaluate", "--planners", "dare", "--weights", str(w), "--pick", "head",
                       "--limit", "1", "--out", str(tmp_path / "eval"))
    lines = err.strip().splitlines()
    assert rc == 1 and lines == ["dare-jax: error: pick 'head' needs weights with a hop head, and these have none "
                                 "(train with --set hop_loss=W, or pick 'majority')"], err
    assert not (tmp_path / "eval").exists()


def test_pick_head_escape_without_hot_after_is_one_line(capsys, tmp_path):
    """``--pick head-escape`` gives way to the majority from a node's hot_after-th visit: with
    ``--hot-after 0`` (never) it would be ``head`` under another name, so it stops with one line."""
    rc, out, err = run(capsys, "evaluate", "--planners", "dare", "--pick", "head-escape", "--hot-after", "0",
                       "--limit", "1", "--out", str(tmp_path / "eval"))
    lines = err.strip().splitlines()
    assert rc == 1 and lines == ["dare-jax: error: pick head-escape gives way to the majority from a node's "
                                 "hot_after-th visit, so it needs hot_after >= 1, got 0"], err
    assert not (tmp_path / "eval").exists()


def test_export_names_a_reproduce_file_it_cannot_use(capsys, tmp_path):
    """``export --reproduce FILE``: a missing or empty FILE is one line, before anything is written."""
    (tmp_path / "empty.md").write_text("  \n")
    for f, says in (("none.md", "cannot read it as text"), ("empty.md", "the file is empty")):
        rc, out, err = run(capsys, "export", str(tmp_path / "run"), "--out", str(tmp_path / "w.npz"),
                           "--reproduce", str(tmp_path / f))
        lines = err.strip().splitlines()
        assert rc == 1 and len(lines) == 1 and lines[0].startswith(f"dare-jax: error: --reproduce {tmp_path / f}: {says}")
    assert not (tmp_path / "w.npz").exists()


def test_recipe_keeps_the_time_of_a_step_cut_off_with_the_host(tmp_path):
    """A step killed with everything (a host stop: no row of its own) leaves its heartbeat,
    which becomes its "cut off" row in times.tsv when the recipe runs again; the rerun's own
    row follows, and a bad heartbeat period is one line."""
    import signal
    import subprocess
    import time

    fake = tmp_path / "dare-jax"
    fake.write_text("#!/usr/bin/env bash\n[[ -e $FAKE_FAIL ]] && exit 3\nsleep 600\n")
    fake.chmod(0o755)
    (tmp_path / "maps").mkdir()
    r = tmp_path / "r"
    env = {**os.environ, "DARE_JAX": str(fake), "DARE_MAPS_DIR": str(tmp_path / "maps"), "DARE_RECIPE_BEAT": "1",
           "FAKE_FAIL": str(tmp_path / "fail")}
    p = subprocess.Popen(["bash", str(RECIPE), str(r)], env=env, start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    heart = r / "running" / "corpus"
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not (heart.is_file() and int(heart.read_text() or 0) >= 2):
        time.sleep(0.2)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    assert not (r / "times.tsv").exists()
    beat = int(heart.read_text())
    assert beat >= 2
    (tmp_path / "fail").touch()
    rc = subprocess.run(["bash", str(RECIPE), str(r)], env=env, capture_output=True, text=True).returncode
    assert rc == 3
    rows = [line.split("\t") for line in (r / "times.tsv").read_text().splitlines()]
    # the cut-off run's heartbeat, then the rerun's own row (a second or so: a loaded machine)
    assert rows[0] == ["corpus", str(beat), "cut off"] and len(rows) == 2, rows
    assert rows[1][0] == "corpus" and rows[1][2] == "stopped (3)" and 0 <= int(rows[1][1]) < 60, rows
    assert not heart.exists()
    bad = subprocess.run(["bash", str(RECIPE), str(r)], env={**env, "DARE_RECIPE_BEAT": "0.5"},
                         capture_output=True, text=True)
    assert bad.returncode == 1 and bad.stderr.strip() == "dare_cpu.sh: DARE_RECIPE_BEAT 0.5 is not a whole number of seconds"
