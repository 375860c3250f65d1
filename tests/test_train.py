"""Training: sharded step == single-device step, exact resume, checkpoints, export, errors."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

from dare_jax.core.errors import DareError
from dare_jax.train.loop import RunSpec, train
from tests.helpers import TINY

ROOT = Path(__file__).resolve().parents[1]
FAST = {"val_every": 4, "ckpt_every": 4, "log_every": 2, "rollout_every": 0, "val_batches": 1, "batch_size": 4}
# The jitted train step is compiled once per train config (``steps`` is one of its fields), so
# the runs of this file share one: 8 steps with symmetry augmentation (part of the exact
# stream too), shorter runs stop early with ``stop_at`` instead of changing ``steps``.
AUG = {**FAST, "augment": True}
STEPS = 8


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


@pytest.fixture(scope="module")
def full_run(tiny_corpus, tmp_path_factory):
    """One uninterrupted run (seed 0, lr 1e-3, ``STEPS`` steps): the reference of the resume,
    interrupt and sweep tests and the weights of the ``--init`` test. Tests only read it."""
    out = tmp_path_factory.mktemp("train") / "full"
    res = train("test", [tiny_corpus], [RunSpec(out, 0, 1e-3)], steps=STEPS, overrides=AUG, progress=False)
    assert res[0]["step"] == STEPS
    return out


@pytest.fixture(scope="module")
def init_ema():
    """The test preset's initial EMA parameters (one run, seed 0)."""
    from dare_jax.core.model_config import preset
    from dare_jax.train.loop import new_states

    mc, tc = preset("test")
    return jax.tree_util.tree_map(lambda x: x[0], new_states(mc, tc, TINY, [0], [1e-3]).ema)


@pytest.mark.slow  # four XLA devices in a subprocess: two compiles of the train step, ~2.5 min
def test_sharded_step_matches_single_device(tiny_corpus, tmp_path):
    script = textwrap.dedent(f"""
        import jax, numpy as np, jax.numpy as jnp
        from dare_jax.runs.runtime import enable_compilation_cache, batch_sharding
        enable_compilation_cache()  # off in the suite (DARE_JAX_CACHE=off, see conftest)
        from dare_jax.data.reader import CorpusReader
        from dare_jax.core.model_config import preset
        from dare_jax.model.graph_batch import FlatGraph
        from dare_jax.train.data import pack_batch
        from dare_jax.train.loop import new_states, device_putter
        from dare_jax.train.step import make_train_step
        from tests.helpers import TINY
        assert jax.device_count() == 4
        mc, tc = preset("test")
        r = CorpusReader({str(tiny_corpus)!r}, TINY, "all")
        b = next(r.batches(8, seed=1))
        fn = make_train_step(mc, tc)
        out = []
        for n_dev, put in ((1, jnp.asarray), (4, device_putter(batch_sharding()))):
            packs, actions = pack_batch(b, TINY, n_dev, 64)
            st = new_states(mc, tc, TINY, [0], [1e-3])
            for _ in range(2):
                st, m = fn(st, FlatGraph(**{{k: put(v) for k, v in packs.items()}}), put(actions))
            out.append((float(m["loss"][0]), [np.asarray(x) for x in jax.tree_util.tree_leaves(st.params)]))
        (l1, p1), (l4, p4) = out
        assert abs(l1 - l4) < 1e-5, (l1, l4)
        err = max(float(np.abs(a - c).max()) for a, c in zip(p1, p4))
        assert err < 1e-5, err
        print("OK", l1, l4, err)
    """)
    env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip(),
               PYTHONPATH=str(ROOT))
    res = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "OK" in res.stdout, res.stdout + res.stderr


def test_resume_is_exact_and_checkpoints_keep_best(tiny_corpus, tmp_path, full_run, capsys):
    train("test", [tiny_corpus], [RunSpec(tmp_path / "cut", 0, 1e-3)], steps=STEPS, stop_at=4, overrides=AUG,
          progress=False)
    train("test", [tiny_corpus], [RunSpec(tmp_path / "cut", 0, 1e-3)], steps=STEPS, resume=True, overrides=AUG,
          progress=False)
    from dare_jax.train.weights import load_run_params

    _, a, ia = load_run_params(full_run, which="latest", ema=False)
    _, b, ib = load_run_params(tmp_path / "cut", which="latest", ema=False)
    assert ia["step"] == ib["step"] == 8
    for x, y in zip(_leaves(a), _leaves(b)):
        np.testing.assert_allclose(x, y, atol=1e-6)
    # a damaged newest checkpoint: named, kept aside, and the resume starts from the newest
    # intact one (step 4), reaching what the uninterrupted run did
    ck = tmp_path / "cut" / "checkpoints"
    assert {"4", "8"} <= {p.name for p in ck.iterdir()}
    item = next(p for p in (ck / "8").iterdir() if p.is_dir() and p.name != "metrics")
    shutil.rmtree(item)  # a missing item folder
    kept = {str(p.relative_to(ck / "8")) for p in (ck / "8").rglob("*")}
    res = train("test", [tiny_corpus], [RunSpec(tmp_path / "cut", 0, 1e-3)], steps=STEPS, resume=True, overrides=AUG,
                progress=False)
    assert res[0]["step"] == 8
    err = capsys.readouterr().err
    assert f"checkpoint {ck}/8 is damaged" in err and "resuming from step 4, the newest intact checkpoint" in err
    moved = tmp_path / "cut" / "checkpoints-damaged" / "8"
    assert {str(p.relative_to(moved)) for p in moved.rglob("*")} == kept  # never deleted
    _, b, ib = load_run_params(tmp_path / "cut", which="latest", ema=False)
    assert ib["step"] == 8
    for x, y in zip(_leaves(a), _leaves(b)):
        np.testing.assert_allclose(x, y, atol=1e-6)
    steps = sorted(int(p.name) for p in (full_run / "checkpoints").iterdir() if p.name.isdigit())
    assert 8 in steps and len(steps) <= 1 + 2  # latest + best 2 (test preset keep_best = 2)
    recs = [json.loads(x) for x in (full_run / "metrics.jsonl").read_text().splitlines()]
    from dare_jax.runs.checkpoints import best_step, manager

    mgr = manager(full_run, 2)
    assert all(mgr.metrics(s) is not None for s in steps)
    vals = {r["step"]: r["val_loss"] for r in recs if r["kind"] == "val"}
    assert best_step(mgr) == min(vals, key=vals.get)  # the best validation step is kept
    assert {"train", "val"} <= {r["kind"] for r in recs}
    assert (full_run / "loss.png").is_file() and any((full_run / "tb").iterdir())


def test_interrupt_saves_the_current_step_and_resumes_exactly(tiny_corpus, tmp_path, monkeypatch, full_run):
    """Ctrl-C (or SIGTERM) between checkpoints keeps the steps taken: a checkpoint at the
    last finished step (a second Ctrl-C while it is written does not abort it), from which
    --resume reaches what an uninterrupted run does."""
    import dare_jax.train.loop as loop

    class Interrupted(loop.Prefetcher):
        served = 0

        def __next__(self):
            if Interrupted.served == 6:  # steps 1..6 done, the last regular checkpoint at 4
                raise KeyboardInterrupt
            Interrupted.served += 1
            return super().__next__()

    real_save = loop.ckpt.save

    def save_under_fire(mgr, state, metrics):
        if int(np.asarray(state.step).reshape(-1)[0]) == 6:  # the interrupt's checkpoint:
            os.kill(os.getpid(), signal.SIGINT)  # an impatient second Ctrl-C while it is written
        return real_save(mgr, state, metrics)

    original, handler = loop.Prefetcher, signal.getsignal(signal.SIGINT)
    monkeypatch.setattr(loop, "Prefetcher", Interrupted)
    monkeypatch.setattr(loop.ckpt, "save", save_under_fire)
    with pytest.raises(KeyboardInterrupt):
        train("test", [tiny_corpus], [RunSpec(tmp_path / "cut", 0, 1e-3)], steps=STEPS, overrides=AUG, progress=False)
    from dare_jax.train.weights import load_run_params
    from dare_jax.runs.checkpoints import manager

    assert manager(tmp_path / "cut", 2).latest_step() == 6
    assert signal.getsignal(signal.SIGINT) is handler  # handlers restored
    monkeypatch.setattr(loop, "Prefetcher", original)
    monkeypatch.setattr(loop.ckpt, "save", real_save)
    res = train("test", [tiny_corpus], [RunSpec(tmp_path / "cut", 0, 1e-3)], steps=STEPS, resume=True,
                overrides=AUG, progress=False)
    assert res[0]["step"] == 8
    _, a, ia = load_run_params(full_run, which="latest", ema=False)
    assert ia["step"] == 8
    _, b, _ = load_run_params(tmp_path / "cut", which="latest", ema=False)
    for x, y in zip(_leaves(a), _leaves(b)):
        np.testing.assert_allclose(x, y, atol=1e-6)


def test_bad_inputs_are_named(tiny_corpus, tmp_path):
    run = tmp_path / "run"
    kw = {"steps": STEPS, "overrides": AUG, "progress": False}
    train("test", [tiny_corpus], [RunSpec(run, 0, 1e-3)], stop_at=2, **kw)
    with pytest.raises(DareError, match="already holds this run"):
        train("test", [tiny_corpus], [RunSpec(run, 0, 1e-3)], stop_at=2, **kw)
    with pytest.raises(DareError, match="another train"):
        train("test", [tiny_corpus], [RunSpec(run, 0, 1e-3)], steps=STEPS + 1, overrides=AUG, progress=False,
              resume=True)
    with pytest.raises(DareError, match="another seed"):
        train("test", [tiny_corpus], [RunSpec(run, 1, 1e-3)], stop_at=2, resume=True, **kw)
    # another corpus is refused; the same corpus at another path resumes
    from dare_jax.data.store import CorpusWriter
    from dare_jax.data.synthetic import synthetic_episode

    other = tmp_path / "other"
    with CorpusWriter(other, TINY, {"producer": "tests", "maps": "generated:4:0"}, 8) as w:
        for i in range(24):
            w.add(synthetic_episode(TINY, i, steps=30, seed=100 + i))
    with pytest.raises(DareError, match="another corpus"):
        train("test", [other], [RunSpec(run, 0, 1e-3)], stop_at=2, resume=True, **kw)
    moved = tmp_path / "moved"
    shutil.copytree(tiny_corpus, moved)
    assert train("test", [moved], [RunSpec(run, 0, 1e-3)], stop_at=2, resume=True, **kw)[0]["step"] == 2
    # a damaged checkpoint
    ck = run / "checkpoints" / "2"
    for f in ck.rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and "metrics" not in f.parts:
            f.write_bytes(b"garbage")
    with pytest.raises(DareError, match="cannot be restored"):
        train("test", [tiny_corpus], [RunSpec(run, 0, 1e-3)], stop_at=2, resume=True, **kw)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DareError):
        train("test", [empty], [RunSpec(tmp_path / "r2", 0, 1e-3)], stop_at=2, **kw)


def test_export_roundtrip_and_refusals(tmp_path, init_ema):
    from dare_jax.model.export import export_params, load_weights
    from dare_jax.core.model_config import preset
    from dare_jax.core.weights import MANIFEST_KEY
    from tests.helpers import TINY

    mc, _ = preset("test")
    params = init_ema
    f = export_params(params, mc, TINY, tmp_path / "w.npz", {"note": "test"})
    mc2, p2, man = load_weights(f, TINY)
    assert mc2 == mc and man["meta"]["note"] == "test"
    for x, y in zip(_leaves(params), _leaves(p2)):
        np.testing.assert_array_equal(x, y)
    z = dict(np.load(f))
    z["noise/head/bias"] = z["noise/head/bias"] + 1
    np.savez(tmp_path / "tampered.npz", **z)
    with pytest.raises(DareError, match="checksum"):
        load_weights(tmp_path / "tampered.npz", TINY)
    m = json.loads(bytes(z[MANIFEST_KEY]).decode())
    m["version"] = 99
    z[MANIFEST_KEY] = np.frombuffer(json.dumps(m).encode(), np.uint8)
    np.savez(tmp_path / "v99.npz", **z)
    with pytest.raises(DareError, match="version"):
        load_weights(tmp_path / "v99.npz", TINY)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DareError, match="not a readable"):
        load_weights(tmp_path / "junk.npz", TINY)
    # a file's recommended votes are the planners' default; an explicit value wins
    from dare_jax.onboard.planner import OnboardPlanner
    from dare_jax.model.planner import load_dare

    f5 = export_params(params, mc, TINY, tmp_path / "w5.npz", votes=5)
    assert "majority of 5" in load_dare(str(f5), TINY).description
    assert "majority" not in load_dare(str(f5), TINY, votes=1).description
    assert "majority" not in load_dare(str(f), TINY).description
    assert OnboardPlanner.from_file(f5).votes == 5 and OnboardPlanner.from_file(f).votes == 1
    with pytest.raises(DareError, match="votes"):
        export_params(params, mc, TINY, tmp_path / "w0.npz", votes=0)
    # the same for the temperature (scale of DDIM's initial noise); files before it read 1
    ft = export_params(params, mc, TINY, tmp_path / "wt.npz", votes=5, temperature=0.5)
    assert "temperature 0.5" in load_dare(str(ft), TINY).description
    assert "temperature" not in load_dare(str(ft), TINY, temperature=1.0).description
    assert "temperature" not in load_dare(str(f5), TINY).description
    assert OnboardPlanner.from_file(ft).temperature == 0.5 and OnboardPlanner.from_file(f5).temperature == 1.0
    fh = export_params(params, mc, TINY, tmp_path / "wh.npz", temperature=0.5, hot_after=3)
    assert "3rd visit" in load_dare(str(fh), TINY).description and "visit" not in load_dare(str(ft), TINY).description
    assert OnboardPlanner.from_file(fh).hot_after == 3 and OnboardPlanner.from_file(ft).hot_after == 0
    for bad in (-0.5, float("nan"), "warm"):
        with pytest.raises(DareError, match="temperature"):
            export_params(params, mc, TINY, tmp_path / "wb.npz", temperature=bad)
        with pytest.raises(DareError, match="temperature"):
            load_dare(str(f5), TINY, temperature=bad)


def test_export_folds_coord_scale_into_the_embedding(tmp_path):
    import dataclasses

    import jax.numpy as jnp

    from dare_jax.core.model_config import preset
    from dare_jax.model.export import export_params, load_weights
    from dare_jax.model.policy import DarePolicy
    from dare_jax.train.loop import _sample_graph, new_states
    from tests.helpers import TINY

    mc, tc = preset("test")
    mc = dataclasses.replace(mc, coord_scale=24.0)
    params = jax.tree_util.tree_map(lambda x: x[0], new_states(mc, tc, TINY, [0], [1e-3]).ema)
    g = _sample_graph(mc, TINY, 32)
    rng = np.random.default_rng(0)
    g = g.replace(feats=jnp.asarray(rng.normal(0, 0.05, g.feats.shape), jnp.float32))
    mc2, p2, _ = load_weights(export_params(params, mc, TINY, tmp_path / "w.npz"), TINY)
    assert mc2.coord_scale == 1.0 and mc2 == dataclasses.replace(mc, coord_scale=1.0)
    want = DarePolicy(mc).apply({"params": params}, g, method=DarePolicy.encode)
    got = DarePolicy(mc2).apply({"params": p2}, g, method=DarePolicy.encode)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-5)
    assert np.abs(np.asarray(want)).max() > 0


# the DARE rollouts below: 4 episodes of 12 steps (one compile per planner, shared shapes)
ROLL_STEPS = 12


@pytest.mark.slow  # five compiles of a DARE rollout, ~2.5 min
def test_temperature_zero_makes_the_plan_independent_of_the_noise_key(init_ema):
    """x_T = temperature * N(0, I): at 0 every sample starts from zeros, so neither the key
    nor the votes change the hop; at 1 (as trained) the keys do."""
    import jax.numpy as jnp

    from dare_jax.planners.rollout import rollout
    from dare_jax.core.model_config import preset
    from dare_jax.model.planner import make_dare
    from tests.helpers import TINY, tiny_maps

    mc, _ = preset("test")
    params = init_ema
    free, start = tiny_maps(1)
    free, start = jnp.asarray(np.repeat(free, 4, 0)), jnp.asarray(np.repeat(start, 4, 0))
    keys = jax.random.split(jax.random.key(3), 4)

    def plans(**kw):
        _, tr = rollout(make_dare(mc, TINY, **kw).with_params(params), keys, free, start, TINY, ROLL_STEPS, True)
        return np.asarray(tr.plan)  # [steps, B, plan]

    cold = plans(temperature=0.0)
    assert (cold == cold[:, :1]).all()  # four keys, one plan sequence
    np.testing.assert_array_equal(plans(temperature=0.0, votes=3), cold)
    warm = plans()  # the default temperature, 1 (the default planner: the same compile as the next test's)
    assert not (warm == warm[:, :1]).all()
    # hot_after 1: every node is hot from its first visit, so the keys matter again
    hot = plans(temperature=0.0, hot_after=1)
    assert not (hot == hot[:, :1]).all()
    np.testing.assert_array_equal(plans(temperature=0.0, hot_after=99), cold)
    with pytest.raises(DareError, match="hot_after"):
        make_dare(mc, TINY, temperature=0.5, hot_after=-1)


@pytest.mark.slow  # a DARE rollout compile, ~45 s; test_onboard runs the JAX DARE planner too
def test_dare_planner_explores_in_batched_rollouts(init_ema):
    import jax.numpy as jnp

    from dare_jax.planners.rollout import rollout
    from dare_jax.core.model_config import preset
    from dare_jax.model.planner import make_dare
    from tests.helpers import TINY, tiny_maps

    mc, _ = preset("test")
    params = init_ema
    free, start = tiny_maps(2)
    free, start = np.tile(free, (2, 1, 1)), np.tile(start, (2, 1))  # 4 episodes on 2 maps
    pl = make_dare(mc, TINY).with_params(params)
    keys = jax.random.split(jax.random.key(0), 4)
    st, tr = rollout(pl, keys, jnp.asarray(free), jnp.asarray(start), TINY, ROLL_STEPS, True)
    assert np.asarray(tr.accepted).all()  # the fallback keeps every hop on an edge
    assert int(np.asarray(st.refused).sum()) == 0
    plan = np.asarray(tr.plan)
    assert (plan[:, :, 0] >= 0).all() and (plan[:, :, 7:] == -1).all()
    # same keys, same episode
    st2, _ = rollout(pl, keys, jnp.asarray(free), jnp.asarray(start), TINY, ROLL_STEPS)
    np.testing.assert_array_equal(np.asarray(st.distance), np.asarray(st2.distance))


def test_majority_vote_takes_the_most_common_hop_earliest_on_ties():
    import jax.numpy as jnp

    from dare_jax.model.planner import majority

    assert int(majority(jnp.array([1, 5, 5]), 25)) == 1
    assert int(majority(jnp.array([3, 5, 5, 3, 7]), 25)) == 0
    assert int(majority(jnp.array([9]), 25)) == 0
    assert int(majority(jnp.array([2, 4, 6, 6]), 25)) == 2


def test_closed_loop_checks_default_to_the_one_map_source_of_the_corpora():
    """Without ``--rollout-maps`` the checks run on the corpora's map source past the maps
    they left out, also for a corpus merged from worker parts (whose metas differ in their
    shard) and for several corpora on one source; corpora on two sources, or one without a
    source, get no default."""
    from dare_jax.train.loop import default_rollout_maps

    def part(shard, maps="m/train", skip=200):
        return {"maps": maps, "skip_maps": skip, "shard": shard}

    workers = {"meta": {"merged": [{"corpus": "a", "meta": part("0/2")}, {"corpus": "b", "meta": part("1/2")}]}}
    one = {"meta": part(None)}
    assert default_rollout_maps([one]) == "m/train@200"
    assert default_rollout_maps([workers]) == "m/train@200"
    assert default_rollout_maps([workers, one, {"meta": {"merged": [{"meta": workers["meta"]}]}}]) == "m/train@200"
    assert default_rollout_maps([{"meta": {"maps": "generated:64:0", "skip_maps": 3}}]) == "generated:64:0"
    assert default_rollout_maps([one, {"meta": part(None, skip=100)}]) is None
    assert default_rollout_maps([one, {"meta": part(None, maps="other")}]) is None
    assert default_rollout_maps([{"meta": {"merged": [{"meta": part("0/2")}, {"meta": {}}]}}]) is None
    assert default_rollout_maps([{"meta": {}}]) is None


def test_checks_asked_for_without_maps_to_run_on_are_said(tmp_path, capsys):
    """``rollout_every`` on corpora that name no map source (and no ``--rollout-maps``): one
    line on stderr says that no checks run and how to name maps; none when the maps are named."""
    from dare_jax.data.store import CorpusWriter
    from dare_jax.data.synthetic import synthetic_episode
    from dare_jax.train.loop import prepare_runs

    data = tmp_path / "nomaps"
    with CorpusWriter(data, TINY, {"producer": "tests"}, 8) as w:
        for i in range(4):
            w.add(synthetic_episode(TINY, i, steps=30, seed=i))
    over = {**FAST, "rollout_every": 2}
    plan = prepare_runs("test", [data], [RunSpec(tmp_path / "a", 0, 1e-3)], steps=4, resume=False, overrides=over,
                        init=None, rollout_maps=None)
    assert plan.roll_maps is None
    assert capsys.readouterr().err.strip() == ("dare-jax: no closed-loop checks (every 2 steps): the corpora name no "
                                               "single map source; --rollout-maps MAPS names one")
    plan = prepare_runs("test", [data], [RunSpec(tmp_path / "b", 0, 1e-3)], steps=4, resume=False, overrides=over,
                        init=None, rollout_maps="generated:2:0")
    assert plan.roll_maps == "generated:2:0" and capsys.readouterr().err == ""


@pytest.mark.slow  # a vmapped group of four runs: its own compile, ~2 min
def test_sweep_vmaps_runs_that_share_shapes(tiny_corpus, tmp_path, full_run):
    from dare_jax.train.sweep import run_sweep

    spec = {"config": "test", "data": [str(tiny_corpus)], "out": str(tmp_path / "sw"), "steps": STEPS,
            "overrides": AUG, "grid": {"lr": [1e-3, 3e-3], "seed": [0, 1]}}
    f = tmp_path / "sweep.json"
    f.write_text(json.dumps(spec))
    rows = run_sweep(f, progress=False)
    assert len(rows) == 4 and len({r["group"] for r in rows}) == 1
    assert (tmp_path / "sw" / "summary.md").is_file()
    # a member of the vmapped group trains as the same run alone (full_run: seed 0, lr 1e-3;
    # data order follows the group's first seed, 0, so compare the seed-0 member); float
    # differences of the batched reductions are amplified by Adam on near-zero gradients,
    # hence the tolerance
    from dare_jax.train.weights import load_run_params

    w0 = [r for r in rows if r["lr"] == 1e-3 and r["seed"] == 0][0]
    _, c, _ = load_run_params(Path(w0["run"]), which="latest", ema=False)
    _, d, info = load_run_params(full_run, which="latest", ema=False)
    assert info["step"] == STEPS
    err = max(float(np.abs(x - y).max()) for x, y in zip(_leaves(c), _leaves(d)))
    assert err < 1e-4, err
    loss = lambda run: [json.loads(x)["loss"] for x in (run / "metrics.jsonl").read_text().splitlines()  # noqa: E731
                        if json.loads(x)["kind"] == "train"]
    np.testing.assert_allclose(loss(Path(w0["run"])), loss(full_run), rtol=1e-4)
    # runs with another lr really differ
    w1 = [r for r in rows if r["lr"] == 3e-3 and r["seed"] == 0][0]
    _, e, _ = load_run_params(Path(w1["run"]), which="latest", ema=False)
    assert max(float(np.abs(x - y).max()) for x, y in zip(_leaves(c), _leaves(e))) > 1e-4


def test_sweep_file_values_the_sweep_reads_are_checked(tmp_path):
    """The values a sweep reads itself (steps, skip_maps, the vmapped lr and seed) are checked
    when the file is read: one line naming the file and the key, not a traceback or a seed
    silently cut to a whole number."""
    from dare_jax.runs.sweep import load_sweep

    f = tmp_path / "s.json"
    base = {"config": "test", "data": ["c"], "steps": 4, "grid": {"lr": [1e-3, 3], "seed": [0, 2]}}
    f.write_text(json.dumps(base))
    assert load_sweep(f) == base
    for change, want in [({"steps": "4"}, "'steps' must be a whole number >= 1, got '4'"),
                         ({"steps": 0}, "'steps' must be a whole number >= 1, got 0"),
                         ({"skip_maps": 1.5}, "'skip_maps' must be a whole number >= 0, got 1.5"),
                         ({"grid": {"seed": [0, 0.5]}}, "grid 'seed' holds 0.5, not a whole number >= 0"),
                         ({"grid": {"seed": [True]}}, "grid 'seed' holds True, not a whole number >= 0"),
                         ({"grid": {"lr": ["x"]}}, "grid 'lr' holds 'x', not a positive number"),
                         ({"grid": {"lr": [0]}}, "grid 'lr' holds 0, not a positive number")]:
        f.write_text(json.dumps({**base, **change}))
        with pytest.raises(DareError) as e:
            load_sweep(f)
        assert str(e.value) == f"sweep file {f}: {want}"


def test_runs_written_before_new_config_fields_still_resume(tmp_path):
    from dare_jax.core.model_config import preset
    from dare_jax.train.loop import CONFIG_FILE, _check_config
    from tests.helpers import TINY

    mc, tc = preset("test")
    want = {"preset": "test", "model": mc.to_dict(), "train": tc.to_dict(), "env": TINY.to_dict(), "seed": 0, "lr": tc.lr}
    old = json.loads(json.dumps(want))
    del old["train"]["augment"], old["train"]["compute_dtype"]  # a run folder from before these fields
    (tmp_path / CONFIG_FILE).write_text(json.dumps(old))
    _check_config(tmp_path, want)
    old["train"]["lr"] = 0.5
    (tmp_path / CONFIG_FILE).write_text(json.dumps(old))
    with pytest.raises(DareError, match="another train"):
        _check_config(tmp_path, want)


def test_dare_executes_the_current_steps_hop_not_the_last_one():
    """Token 0 of a sample re-predicts the hop of step t-1 (docs/semantics.md, "The DARE policy"); the
    planner executes token To - 1, falling back on the directions of the hops after it."""
    import jax.numpy as jnp

    from dare_jax.model.planner import choose_hop
    from tests.helpers import TINY

    d = 2 * TINY.neighbour_radius + 1

    def code(k):
        x = -np.ones(2 * d, np.float32)
        x[k % d], x[d + k // d] = 1.0, 1.0
        return x

    east, north, west = 13, 7, 11  # (dy + 2) * 5 + dx + 2
    x = jnp.asarray(np.stack([code(west), code(north), code(east)] + [code(east)] * 5))
    edges = np.zeros(TINY.n_neighbours, bool)
    edges[[east, north, west]] = True
    k, hops, ok = choose_hop(x, jnp.asarray(edges), TINY, obs_horizon=2)
    assert int(k) == north and bool(ok) and hops.shape == (7,) and int(hops[1]) == east
    edges[north] = False  # not an edge: the best match of (north, east, east) among the rest
    k, _, ok = choose_hop(x, jnp.asarray(edges), TINY, obs_horizon=2)
    assert not bool(ok) and int(k) == east


def test_init_starts_from_trained_weights(tiny_corpus, tmp_path, full_run):
    """``train --init``: weights and EMA start from another run's (or an .npz's), the
    optimiser and step from zero; a model of another config is refused."""
    from dare_jax.core.model_config import preset
    from dare_jax.model.export import export_params
    from dare_jax.train.loop import init_from, new_states
    from tests.helpers import TINY

    base = full_run
    mc, tc = preset("test")
    from dare_jax.train.weights import load_run_params

    _, trained, _ = load_run_params(base, TINY)
    st = init_from(new_states(mc, tc, TINY, [1], [1e-3]), str(base), mc, TINY)
    for a, b, c in zip(_leaves(trained), _leaves(st.params), _leaves(st.ema)):
        np.testing.assert_array_equal(a, b[0])
        np.testing.assert_array_equal(a, c[0])
    assert int(st.step[0]) == 0
    npz = export_params(trained, mc, TINY, tmp_path / "w.npz")
    res = train("test", [tiny_corpus], [RunSpec(tmp_path / "ft", 1, 1e-3)], steps=STEPS, stop_at=2, overrides=AUG,
                progress=False, init=str(npz))
    assert json.loads((tmp_path / "ft" / "config.json").read_text())["init"] == str(npz) and res
    import dataclasses

    other = export_params(trained, dataclasses.replace(mc, dropout=0.5), TINY, tmp_path / "o.npz")
    with pytest.raises(DareError, match="model config differs"):
        init_from(new_states(mc, tc, TINY, [1], [1e-3]), str(other), mc, TINY)


def test_init_grows_a_model_by_identity_layers(tiny_corpus, tmp_path):
    """``--init`` into a model with more encoder / noise-model layers: the old layers keep
    their weights, the new ones start as the identity, so the grown model predicts exactly
    what the file did; removing layers or changing a width is refused."""
    import dataclasses

    import jax.numpy as jnp

    from dare_jax.core.model_config import preset
    from dare_jax.model.export import export_params, load_weights
    from dare_jax.model.policy import DarePolicy, fresh_params, grow_params
    from dare_jax.model.graph_batch import as_flat_graph, pack
    from dare_jax.train.loop import init_from, new_states

    mc, tc = preset("test")
    trained = fresh_params(mc, TINY, seed=5)
    npz = export_params(trained, mc, TINY, tmp_path / "w.npz")
    big = dataclasses.replace(mc, enc_layers=mc.enc_layers + 2, noise_layers=mc.noise_layers + 1)
    st = init_from(new_states(big, tc, TINY, [1], [1e-3]), str(npz), big, TINY)
    grown = jax.tree_util.tree_map(lambda x: x[0], st.params)
    assert f"layer{big.enc_layers - 1}" in grown["encoder"] and f"layer{big.noise_layers - 1}" in grown["noise"]
    np.testing.assert_array_equal(grown["encoder"]["layer0"]["attn"]["query"]["kernel"],
                                  trained["encoder"]["layer0"]["attn"]["query"]["kernel"])
    new = grown["encoder"][f"layer{big.enc_layers - 1}"]
    assert not np.any(np.asarray(new["ffn"]["fc2"]["kernel"])) and np.any(np.asarray(new["ffn"]["fc1"]["kernel"]))
    rng = np.random.default_rng(0)
    to, n = mc.obs_horizon, TINY.n_nodes
    mask = np.zeros((to, n), bool)
    mask[:, : n // 2] = True
    edges = rng.random((to, n, TINY.n_neighbours)) < 0.4
    g = as_flat_graph(pack(rng.normal(size=(to, n, mc.node_dim)).astype(np.float32), mask, edges,
                           np.zeros(to, np.int64), TINY))
    x = jnp.asarray(rng.normal(size=(1, mc.pred_horizon, mc.action_dim)), jnp.float32)
    k = jnp.array([3])
    _, file_params, _ = load_weights(npz, TINY)
    a = DarePolicy(mc).apply({"params": file_params}, g, x, k)
    b = DarePolicy(big).apply({"params": grown}, g, x, k)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-6)
    assert float(jnp.abs(a).max()) > 0
    with pytest.raises(DareError, match="only grow"):
        grow_params(trained, fresh_params(mc, TINY), big, mc)
    wide = dataclasses.replace(big, d_model=2 * mc.d_model)
    with pytest.raises(DareError, match="model config differs.*d_model"):
        init_from(new_states(wide, tc, TINY, [1], [1e-3]), str(npz), wide, TINY)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow  # two processes compile the train step side by side, twice, and the reference: ~6 min
def test_two_processes_train_and_resume_one_run_equal_to_one_process(tiny_corpus, tmp_path):
    """``jax.distributed`` on two local CPU processes (gloo collectives), one device each, the
    batch split between them: ``dare-jax train`` stopped at step 4 and resumed reaches exactly
    the state of one process training on two devices, and the run folder holds one log."""
    out = tmp_path / "two"
    args = [sys.executable, "-m", "dare_jax", "train", "--data", str(tiny_corpus), "--config",
            "test", "--steps", str(STEPS), "--batch", str(AUG["batch_size"]), "--rollout-every", "0", "--seed", "0",
            "--lr", "1e-3", "--set", *(f"{k}={str(v).lower()}" for k, v in AUG.items()
                                        if k not in ("batch_size", "rollout_every"))]

    def launch(*extra):
        port, procs = _free_port(), []
        for i in range(2):
            env = dict(os.environ, DARE_JAX_DISTRIBUTED="1", DARE_JAX_COORDINATOR=f"127.0.0.1:{port}",
                       DARE_JAX_NUM_PROCESSES="2", DARE_JAX_PROCESS_ID=str(i), PYTHONPATH=str(ROOT))
            procs.append(subprocess.Popen([*args, "--out", str(out), *extra], env=env, stdout=subprocess.PIPE,
                                          stderr=subprocess.PIPE, text=True))
        outs = [p.communicate(timeout=900) for p in procs]
        for p, (o, e) in zip(procs, outs):
            assert p.returncode == 0, e[-4000:]
        return json.loads(outs[0][0].strip().splitlines()[-1])

    assert launch("--stop-at", "4")["step"] == 4
    res = launch("--resume")
    assert res["step"] == STEPS and res["devices"] == 2
    one = tmp_path / "one"  # the reference: one process, its CPU split into two devices
    r = subprocess.run([*args, "--out", str(one)], env=dict(os.environ, DARE_JAX_CPU_DEVICES="2", PYTHONPATH=str(ROOT)),
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-4000:]
    from dare_jax.train.weights import load_run_params

    _, a, ia = load_run_params(one, which="latest", ema=False)
    _, b, ib = load_run_params(out, which="latest", ema=False)
    assert ia["step"] == ib["step"] == STEPS
    for x, y in zip(_leaves(a), _leaves(b)):
        np.testing.assert_array_equal(x, y)
    recs = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    keys = [(r["kind"], r["step"]) for r in recs]
    assert len(keys) == len(set(keys)) and ("val", STEPS) in keys  # written once, by process 0
    assert (out / "loss.png").is_file() and json.loads((out / "config.json").read_text())["seed"] == 0


def test_diffusion_batch_trains_several_noise_draws_on_one_encoding(tiny_corpus, init_ema):
    """``diffusion_batch`` M: a sample's loss is the mean over M (step, noise) draws of its one
    encoded condition; M = 1 is the single-draw loss, bit for bit."""
    import jax.numpy as jnp

    from dare_jax.core.model_config import TrainConfig, preset
    from dare_jax.core.schedule import cosine_schedule
    from dare_jax.data.reader import CorpusReader
    from dare_jax.model.graph_batch import FlatGraph
    from dare_jax.model.policy import DarePolicy
    from dare_jax.train.data import pack_batch
    from dare_jax.train.step import per_sample_loss

    mc, _ = preset("test")
    packs, actions = pack_batch(next(CorpusReader(tiny_corpus, TINY, "all").batches(3, seed=2)), TINY, 1, 64)
    g = FlatGraph(**{k: jnp.asarray(v[0]) for k, v in packs.items()})
    a = jnp.asarray(actions[0])
    keys = jax.random.split(jax.random.key(7), a.shape[0])
    model = DarePolicy(mc)
    ac = jnp.asarray(cosine_schedule(mc.diffusion_steps)["alphas_cumprod"])
    cond = model.apply({"params": init_ema}, g, method=DarePolicy.encode).reshape(a.shape[0], mc.obs_horizon, -1)

    def reference(draws):  # each draw through the noise model on its own (the first two samples)
        out = []
        for i in range(2):
            k_t, k_n, _ = jax.random.split(keys[i], 3)
            ks = jax.random.randint(k_t, () if draws == 1 else (draws,), 0, mc.diffusion_steps).reshape(-1)
            eps = jax.random.normal(k_n, (() if draws == 1 else (draws,)) + a.shape[1:]).reshape((-1,) + a.shape[1:])
            losses = []
            for k, e in zip(ks, eps):
                x = jnp.sqrt(ac[k]) * a[i] + jnp.sqrt(1 - ac[k]) * e
                pred = model.apply({"params": init_ema}, x[None], k[None], cond[i][None],
                                   method=DarePolicy.predict_noise)[0]
                losses.append(jnp.mean((pred - (a[i] if mc.prediction == "sample" else e)) ** 2))
            out.append(np.mean(np.asarray(losses, np.float64)))
        return np.asarray(out)

    one = np.asarray(per_sample_loss(mc, init_ema, g, a, keys, train=False))
    np.testing.assert_array_equal(one, np.asarray(per_sample_loss(mc, init_ema, g, a, keys, train=False, draws=1)))
    np.testing.assert_allclose(one[:2], reference(1), rtol=1e-5)
    four = np.asarray(per_sample_loss(mc, init_ema, g, a, keys, train=False, draws=4))
    np.testing.assert_allclose(four[:2], reference(4), rtol=1e-5)
    assert not np.allclose(four, one)  # more draws, another loss estimate
    with pytest.raises(DareError, match="diffusion_batch"):
        TrainConfig(diffusion_batch=0)
    with pytest.raises(DareError, match="diffusion_batch applies to behaviour cloning"):
        TrainConfig(diffusion_batch=2, teacher_steps=10)


def test_hop_loss_adds_the_cross_entropy_of_a_head_the_export_keeps(tiny_corpus, init_ema, tmp_path):
    """``hop_loss`` w: a sample's loss is the diffusion loss plus w times the cross-entropy of
    a linear head on its current belief feature for the expert's current hop; exported files
    keep the head, ``--init`` from a file without it adds it fresh, and the planners plan
    with it (``pick`` "head") only when the file has one."""
    import dataclasses

    import jax.numpy as jnp

    from dare_jax.core.actions import decode_actions
    from dare_jax.core.model_config import ModelConfig, preset
    from dare_jax.data.reader import CorpusReader
    from dare_jax.model.export import export_params, load_weights
    from dare_jax.model.graph_batch import FlatGraph
    from dare_jax.model.policy import DarePolicy, fresh_params, grow_params, hop_slots
    from dare_jax.train.data import pack_batch
    from dare_jax.train.step import per_sample_loss

    mc, _ = preset("test")
    hmc = dataclasses.replace(mc, hop_loss=0.25)
    fresh = fresh_params(hmc, TINY, seed=0)
    assert set(fresh) == {"encoder", "noise", "hop"}
    assert fresh["hop"]["kernel"].shape == (mc.d_model, hop_slots(mc)) == (mc.d_model, 25)
    plain = fresh_params(mc, TINY, seed=0)
    for part in ("encoder", "noise"):  # the head leaves the other initial values as they were
        for x, y in zip(_leaves(fresh[part]), _leaves(plain[part])):
            np.testing.assert_array_equal(x, y)
    params = {**init_ema, "hop": fresh["hop"]}
    packs, actions = pack_batch(next(CorpusReader(tiny_corpus, TINY, "all").batches(3, seed=2)), TINY, 1, 64)
    g = FlatGraph(**{k: jnp.asarray(v[0]) for k, v in packs.items()})
    a = jnp.asarray(actions[0])
    keys = jax.random.split(jax.random.key(7), a.shape[0])
    base = np.asarray(per_sample_loss(mc, init_ema, g, a, keys, train=False), np.float64)
    with_ce = np.asarray(per_sample_loss(hmc, params, g, a, keys, train=False), np.float64)
    feats = np.asarray(DarePolicy(mc).apply({"params": init_ema}, g, method=DarePolicy.encode), np.float64)
    current = feats.reshape(a.shape[0], mc.obs_horizon, -1)[:, -1]
    logits = current @ np.asarray(params["hop"]["kernel"], np.float64) + np.asarray(params["hop"]["bias"], np.float64)
    hop = decode_actions(np.asarray(actions[0])[:, mc.obs_horizon - 1])
    log_p = logits - logits.max(1, keepdims=True)
    log_p -= np.log(np.exp(log_p).sum(1, keepdims=True))
    ce = -log_p[np.arange(len(hop)), hop]
    assert ce.min() > 0
    np.testing.assert_allclose(with_ce, base + 0.25 * ce, rtol=1e-5)
    from dare_jax.train.step import head_accuracy  # validation's accuracy of the head: its argmax is the hop

    acc = float(head_accuracy(hmc, params, FlatGraph(**{k: jnp.asarray(v) for k, v in packs.items()}),
                              jnp.asarray(actions)))
    assert acc == pytest.approx(np.mean(logits.argmax(1) == hop))

    npz = export_params(params, hmc, TINY, tmp_path / "w.npz", votes=3, pick="head")
    fmc, file_params, manifest = load_weights(npz, TINY)
    assert fmc == hmc and set(file_params) == {"encoder", "noise", "hop"} and manifest["schedule"]["pick"] == "head"
    np.testing.assert_array_equal(file_params["hop"]["kernel"], params["hop"]["kernel"])
    from dare_jax.model.planner import load_dare
    from dare_jax.onboard.planner import OnboardPlanner, OnboardWeightsError

    assert "the hop head of 3 samples" in load_dare(str(npz), TINY).description
    assert "majority of 3" in load_dare(str(npz), TINY, pick="majority").description
    assert "the hop head (the majority on a hot node) of 3 samples" in \
        load_dare(str(npz), TINY, pick="head-escape", hot_after=2).description
    assert OnboardPlanner.from_file(npz).pick == "head"
    plain_npz = export_params(init_ema, mc, TINY, tmp_path / "plain.npz")
    fmc, file_params, manifest = load_weights(plain_npz, TINY)
    assert fmc == mc and set(file_params) == {"encoder", "noise"} and manifest["schedule"]["pick"] == "majority"
    with pytest.raises(DareError, match="pick 'head' needs weights with a hop head"):
        load_dare(str(plain_npz), TINY, pick="head")
    with pytest.raises(OnboardWeightsError, match="pick 'head' needs weights with a hop head"):
        OnboardPlanner.from_file(plain_npz, pick="head")
    with pytest.raises(DareError, match="pick 'head-escape' needs weights with a hop head"):
        load_dare(str(plain_npz), TINY, pick="head-escape", hot_after=2)
    with pytest.raises(OnboardWeightsError, match="pick 'head-escape' needs weights with a hop head"):
        OnboardPlanner.from_file(plain_npz, pick="head-escape", hot_after=2)
    with pytest.raises(DareError, match="pick 'head' needs weights with a hop head"):
        export_params(init_ema, mc, TINY, tmp_path / "bad.npz", pick="head")
    with pytest.raises(DareError, match="pick must be one of majority, head"):
        load_dare(str(npz), TINY, pick="best")
    grown = grow_params(file_params, fresh, fmc, hmc)  # --init from the file into a model with the head
    np.testing.assert_array_equal(grown["hop"]["kernel"], fresh["hop"]["kernel"])
    np.testing.assert_array_equal(grown["encoder"]["embed"]["kernel"], file_params["encoder"]["embed"]["kernel"])
    assert set(grow_params(params, init_ema, hmc, mc)) == {"encoder", "noise"}  # and back without it
    with pytest.raises(DareError, match="hop_loss"):
        ModelConfig(hop_loss=-1.0)
