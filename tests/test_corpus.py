"""The demonstration corpus (dare_jax.data): storage, resumption, samples, batches."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dare_jax.core.config import EnvConfig, small_config
from dare_jax.core.errors import DareError
from dare_jax.data import (
    CorpusReader,
    CorpusWriter,
    action_offsets,
    corpus_info,
    decode_actions,
    encode_actions,
    episode_range,
    merge_corpora,
    node_features,
    offsets_to_actions,
    synthetic_episode,
)
from dare_jax.data.manifest import MANIFEST
from dare_jax.data.reader import is_val_episode
from dare_jax.graph import lattice
from dare_jax.graph.graph import Graph
from dare_jax.graph.observation import observe

# 60 x 80 cells: a 6 x 8 lattice (not square, so x/y or i/j mix-ups show)
CFG = small_config(map_w=80)
META = {"seed": 3, "generator": "test-1"}
observe_jit = jax.jit(observe, static_argnums=1)
KEYS = ("valid", "utility", "guidepost", "edges", "robot", "action", "start")


def episodes(indices, steps=12, cfg=CFG, **kw):
    return [synthetic_episode(cfg, i, steps if isinstance(steps, int) else steps[j], nodes=(8, 40), **kw)
            for j, i in enumerate(indices)]


def write(path, eps, cfg=CFG, meta=META, shard_episodes=2, failed=()):
    with CorpusWriter(path, cfg, meta, shard_episodes=shard_episodes) as w:
        for e in eps:
            w.add(e)
        for f in failed:
            w.add_failed(f, "m", 128, 900.0)
    return Path(path)


def same_episode(a, b):
    for k in ("index", "map", "seed", "steps", "success"):
        assert a[k] == b[k], k
    assert a["distance_m"] == pytest.approx(b["distance_m"], rel=0, abs=0)
    for k in KEYS:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


# ---- round trip ----------------------------------------------------------------------------

def test_round_trip_and_node_features(tmp_path):
    eps = episodes(range(5), steps=[12, 7, 1, 20, 9])
    d = write(tmp_path / "c", eps)
    m = json.loads((d / MANIFEST).read_text())
    assert [s["file"] for s in m["shards"]] == [f"shard-{i:06d}.npz" for i in range(3)]
    assert m["totals"] == {"shards": 3, "episodes": 5, "steps": 49, "failed": 0}
    assert m["meta"] == META and m["config"] == CFG.to_dict()
    assert {"numpy", "dare_jax"} <= set(m["versions"])
    r = CorpusReader(d, CFG, split="all")
    for e in eps:
        same_episode(r.read_episode(e["index"]), e)
    assert len(r) == 49

    # features: equal to observation.observe of a Graph with the same fields
    idx = r.sample_index
    batch = r.samples(np.arange(len(r)))
    by_index = {e["index"]: e for e in eps}
    cells, _ = lattice.node_cells(jnp.asarray(eps[0]["start"]), CFG)
    zeros = jnp.zeros(CFG.n_nodes)
    for b in range(0, len(r), 3):
        e, t = by_index[int(idx[b, 0])], int(idx[b, 1])
        for o, step in enumerate((max(t - 1, 0), t)):
            cells, _ = lattice.node_cells(jnp.asarray(e["start"]), CFG)
            g = Graph(cells=cells, valid=jnp.asarray(e["valid"][step]), edges=jnp.asarray(e["edges"][step]),
                      utility=jnp.asarray(e["utility"][step], jnp.int32), dist=zeros,
                      pred=zeros.astype(jnp.int32), guidepost=jnp.asarray(e["guidepost"][step]),
                      robot=jnp.int32(e["robot"][step]), frontiers=None)
            obs = observe_jit(g, CFG)
            np.testing.assert_array_equal(batch["node_features"][b, o], np.asarray(obs.node_features))
            # one float32 product per position: eager and jit give the same bits
            np.testing.assert_array_equal(batch["node_features"][b, o], np.asarray(observe(g, CFG).node_features))
            np.testing.assert_array_equal(batch["node_mask"][b, o], np.asarray(obs.node_mask))
            np.testing.assert_array_equal(batch["edge_mask"][b, o], np.asarray(obs.edge_mask))
            assert batch["robot"][b, o] == int(obs.robot)
    assert batch["node_features"].dtype == np.float32 and batch["actions"].shape == (len(r), 8, 10)


def test_node_features_formula_default_config():
    cfg = EnvConfig()
    e = synthetic_episode(cfg, 0, 3)
    f = node_features(e["valid"], e["utility"], e["guidepost"], e["robot"].astype(np.int64), cfg)
    i, j = np.divmod(np.arange(cfg.n_nodes), cfg.lattice_w)
    for t in range(3):
        r, v = e["robot"][t], e["valid"][t]
        want = np.zeros((cfg.n_nodes, 5))
        want[:, 0] = (j - j[r]) * cfg.node_resolution / 192
        want[:, 1] = (i - i[r]) * cfg.node_resolution / 192
        want[:, 2] = e["utility"][t] / 39
        want[:, 3] = e["guidepost"][t]
        want[r, 4] = -1
        want[~v] = 0
        np.testing.assert_allclose(f[t], want, rtol=1e-6, atol=1e-7)


def test_writer_rejects_bad_episodes(tmp_path):
    w = CorpusWriter(tmp_path / "c", CFG, META)
    e = episodes([0])[0]
    bad = dict(e, action=e["action"].copy())
    bad["action"][2] = (bad["action"][2] + 1) % CFG.n_neighbours
    with pytest.raises(DareError, match="episode 0: step [12]"):
        w.add(bad)
    with pytest.raises(DareError, match="utility must lie in 0..255"):
        w.add(dict(e, utility=e["utility"].astype(np.int32) + 300))
    with pytest.raises(DareError, match="edges has shape"):
        w.add(dict(e, edges=e["edges"][:, :, :9]))
    with pytest.raises(DareError, match="missing field"):
        w.add({k: v for k, v in e.items() if k != "seed"})
    w.add(e)
    with pytest.raises(DareError, match="already stored"):
        w.add(e)
    with pytest.raises(DareError, match="already stored"):
        w.add_failed(0, "m", 3, 1.0)
    w.close()


# ---- resume, sharding, merge ---------------------------------------------------------------

def test_kill_and_resume(tmp_path):
    d = tmp_path / "c"
    n = 10
    all_eps = {e["index"]: e for e in episodes(range(n), steps=[5 + i for i in range(n)])}
    # first run: killed after episode 6 (two shards of 3 written, episode 6 and a failure buffered)
    w = CorpusWriter(d, CFG, META, shard_episodes=3)
    for i in range(7):
        w.add(all_eps[i])
    w.add_failed(7, "m", 128, 800.0)
    assert sorted(p.name for p in d.glob("shard-*.npz")) == ["shard-000000.npz", "shard-000001.npz"]
    del w  # no close: the kill
    (d / "shard-000002.npz.tmp").write_bytes(b"half a shard")
    (d / "manifest.json.tmp").write_bytes(b"{")
    shutil.copy(d / "shard-000000.npz", d / "shard-000002.npz")  # written, manifest not yet updated
    (d / "notes.txt").write_text("not ours")

    with pytest.raises(DareError, match="already exists"):
        CorpusWriter(d, CFG, META)
    with pytest.raises(DareError, match=r"meta\.seed is 3 in the corpus but 4"):
        CorpusWriter.resume(d, CFG, dict(META, seed=4))
    with pytest.raises(DareError, match="config field sensor_range"):
        CorpusWriter.resume(d, small_config(map_w=80, sensor_range=6.0), META)

    w = CorpusWriter.resume(d, CFG, META, shard_episodes=3)
    assert sorted(p.name for p in w.removed) == ["manifest.json.tmp", "shard-000002.npz",
                                                 "shard-000002.npz.tmp"]
    assert w.done_episodes == set(range(6))
    produced = []
    with w:
        for i in episode_range(n, None):
            if i in w.done_episodes:
                continue
            produced.append(i)
            if i == 7:
                w.add_failed(7, "m", 128, 800.0)
            else:
                w.add(all_eps[i])
    assert produced == [6, 7, 8, 9]
    assert (d / "notes.txt").exists() and not list(d.glob("*.tmp"))

    r = CorpusReader(d, CFG, split="all")
    stored = [e["index"] for e in r.episodes]
    assert sorted(stored) == [0, 1, 2, 3, 4, 5, 6, 8, 9] and len(set(stored)) == len(stored)
    for i in stored:
        same_episode(r.read_episode(i), all_eps[i])
    info = corpus_info(d)
    assert info["episodes"] == 9 and info["failed_dropped"] == 1
    assert info["steps"] == sum(all_eps[i]["steps"] for i in stored)
    assert sum(info["action_hist"]) == info["steps"]
    # resuming a finished corpus changes nothing
    w = CorpusWriter.resume(d, CFG, META)
    assert w.done_episodes == set(range(10)) and w.removed == []
    w.close()


def test_one_writer_per_corpus_folder(tmp_path):
    """A second writer on a folder being written is refused with the holder named (it would
    redo the work and remove the first one's unlisted shards); the lock goes with the first."""
    import os

    d = tmp_path / "c"
    first = CorpusWriter(d, CFG, META, shard_episodes=3)
    for e in episodes(range(4), steps=[5] * 4):
        first.add(e)  # one shard written, not all of it listed yet
    with pytest.raises(DareError, match=rf"corpus {d} is being written by pid {os.getpid()} on "):
        CorpusWriter.resume(d, CFG, META, shard_episodes=3)
    assert len(list(d.glob("shard-*.npz"))) == 1  # the refused writer removed nothing
    first.close()
    with CorpusWriter.resume(d, CFG, META, shard_episodes=3) as again:
        assert again.done_episodes == {0, 1, 2, 3} and again.removed == []
    # a refused new corpus leaves no folder behind; a failed open releases the lock
    with pytest.raises(DareError, match="already exists"):
        CorpusWriter(d, CFG, META)
    CorpusWriter.resume(d, CFG, META).close()


def test_episode_range():
    blocks = [episode_range(10, f"{i}/3") for i in range(3)]
    assert [list(b) for b in blocks] == [[0, 1, 2], [3, 4, 5], [6, 7, 8, 9]]
    assert episode_range(5, None) == range(5)
    assert [list(episode_range(2, f"{i}/4")) for i in range(4)] == [[], [0], [], [1]]
    for bad in ("3/3", "1", "a/b", "-1/2", "1/0"):
        with pytest.raises(DareError, match="expected i/n"):
            episode_range(10, bad)


def test_several_corpora_and_merge(tmp_path):
    n = 8
    dirs = []
    for s in ("0/2", "1/2"):
        dirs.append(write(tmp_path / s.replace("/", "of"), episodes(episode_range(n, s)), shard_episodes=3))
    multi = CorpusReader(dirs, CFG, split="all")
    assert sorted(e["index"] for e in multi.episodes) == list(range(n))
    merged = merge_corpora(dirs, tmp_path / "merged")
    one = CorpusReader(merged, CFG, split="all")
    assert len(one) == len(multi)
    b1 = next(one.batches(16, seed=5))
    b2 = next(multi.batches(16, seed=5))
    for k in b1:
        np.testing.assert_array_equal(b1[k], b2[k])
    with pytest.raises(DareError, match="episode index 0 appears in both"):
        CorpusReader([dirs[0], merged], CFG)
    with pytest.raises(DareError, match="not an empty directory"):
        merge_corpora(dirs, merged)
    other = write(tmp_path / "other", episodes([100], cfg=small_config(map_w=90), steps=4),
                  cfg=small_config(map_w=90))
    with pytest.raises(DareError, match=f"corpus {other}: config field map_w is 90"):
        CorpusReader([dirs[0], other], CFG)


# ---- damaged corpora -----------------------------------------------------------------------

def test_corrupt_shard(tmp_path):
    d = write(tmp_path / "c", episodes(range(6)), shard_episodes=2)
    f = d / "shard-000001.npz"
    f.write_bytes(f.read_bytes()[:-100])
    r = CorpusReader(d, CFG, split="all")
    with pytest.raises(DareError, match="shard .*shard-000001.npz is corrupt or truncated"):
        list(r.batches(8, epochs=1, shuffle=False))
    with pytest.raises(DareError, match="shard-000001.npz"):
        r.read_episode(2)
    same_episode(r.read_episode(0), episodes([0])[0])  # the others stay readable

    r = CorpusReader(d, CFG, split="all", skip_corrupt=True)
    with pytest.warns(RuntimeWarning, match="shard-000001.npz .*skipping it"):
        assert r.verify() == [f]
    seen = {int(i) for b in r.batches(4, epochs=1, drop_last=False) for i in b["episode"]}
    assert seen == {0, 1, 4, 5}
    assert len(r) == 12 * 4

    f.unlink()
    r = CorpusReader(d, CFG, split="all")
    with pytest.raises(DareError, match="shard-000001.npz cannot be read"):
        r.verify()


def test_manifest_and_config_errors(tmp_path):
    with pytest.raises(DareError, match="no such directory"):
        CorpusReader(tmp_path / "nope", CFG)
    (tmp_path / "plain").mkdir()
    with pytest.raises(DareError, match="no manifest.json"):
        CorpusReader(tmp_path / "plain", CFG)
    d = write(tmp_path / "c", episodes(range(3)))
    with pytest.raises(DareError, match=f"corpus {d}: config field map_w is 80 in the corpus but 60"):
        CorpusReader(d, small_config())
    m = json.loads((d / MANIFEST).read_text())
    (d / MANIFEST).write_text(json.dumps(dict(m, version=99)))
    with pytest.raises(DareError, match="format version 99"):
        CorpusReader(d, CFG)
    (d / MANIFEST).write_text("{ not json")
    with pytest.raises(DareError, match="manifest.json is unreadable"):
        corpus_info(d)
    with pytest.raises(DareError, match="split must be"):
        CorpusReader(d, CFG, split="test")


def test_info_lists_missing_shards_and_verify_finds_corrupt_ones(tmp_path, capsys):
    """``corpus_info`` names a shard file that is not there from the manifest alone; with
    ``verify`` it checksums every shard and names the corrupt ones. ``demos info`` prints the
    summary and then ends with one line and exit status 1 when any is missing or corrupt."""
    from dare_jax import cli

    d = write(tmp_path / "c", episodes(range(6)))  # three shards of two episodes
    files = sorted(d.glob("shard-*.npz"))
    ok = corpus_info(d, verify=True)
    assert len(files) == 3 and ok["missing_shards"] == [] and ok["corrupt_shards"] == []
    assert "corrupt_shards" not in corpus_info(d)
    files[1].write_bytes(files[1].read_bytes()[:-10])  # cut short, as by a broken copy
    files[2].unlink()
    info = corpus_info(d)
    assert info["missing_shards"] == [str(files[2])] and info["episodes"] == 6
    assert corpus_info(d, verify=True)["corrupt_shards"] == [str(files[1])]
    assert cli.main(["demos", "info", str(d), "--json"]) == 1
    out, err = capsys.readouterr()
    assert json.loads(out)["missing_shards"] == [str(files[2])]
    assert err.strip() == f"dare-jax: error: corpus {d}: 1 missing of 3 shards (first: {files[2]})"
    assert cli.main(["demos", "info", str(d), "--verify", "--json"]) == 1
    assert capsys.readouterr().err.strip() == (f"dare-jax: error: corpus {d}: 1 missing and 1 corrupt of 3 shards "
                                               f"(first: {files[2]})")


def test_empty_corpus(tmp_path):
    CorpusWriter(tmp_path / "e", CFG, META).close()
    with pytest.raises(DareError, match="holds no episodes"):
        CorpusReader(tmp_path / "e", CFG)
    info = corpus_info(tmp_path / "e")
    assert info["episodes"] == 0 and info["bytes_per_step"] is None
    d = write(tmp_path / "c", episodes(range(3)))
    with pytest.raises(DareError, match="'val' split holds no episodes"):
        CorpusReader(d, CFG, split="val", val_fraction=0.0)
    short = write(tmp_path / "s", episodes(range(2), steps=6))
    with pytest.raises(DareError, match="shorter than 7 steps"):
        CorpusReader(short, CFG, split="all", pad_end=False)


# ---- samples -------------------------------------------------------------------------------

def test_sample_windows(tmp_path):
    e = episodes([0], steps=10)[0]
    d = write(tmp_path / "c", [e, episodes([1], steps=3)[0]])
    a, rb, S = list(e["action"]), e["robot"], CFG.n_neighbours // 2

    r = CorpusReader(d, CFG, split="all", pad_end=True)
    idx = r.sample_index
    assert idx[idx[:, 0] == 0, 1].tolist() == list(range(10))
    assert idx[idx[:, 0] == 1, 1].tolist() == [0, 1, 2]
    want = {0: [a[0], a[0]] + a[1:7], 1: a[0:8], 3: a[2:10], 4: a[3:10] + [S], 9: [a[8], a[9]] + [S] * 6}
    obs = {0: (0, 0), 1: (0, 1), 3: (2, 3), 4: (3, 4), 9: (8, 9)}
    for t, acts in want.items():
        b = r.samples([t])
        assert b["action_k"][0].tolist() == acts, t
        assert b["robot"][0].tolist() == [rb[obs[t][0]], rb[obs[t][1]]]
        np.testing.assert_array_equal(b["node_mask"][0], e["valid"][list(obs[t])])
        np.testing.assert_array_equal(b["actions"][0], encode_actions(np.array(acts), CFG))
    b = r.samples([10, 12])  # the 3-step episode
    assert b["action_k"][0].tolist() == [r.read_episode(1)["action"][0]] * 2 + \
        r.read_episode(1)["action"][1:3].tolist() + [S] * 4
    assert b["action_k"][1].tolist()[2:] == [S] * 6

    r = CorpusReader(d, CFG, split="all", pad_end=False)
    assert r.sample_index.tolist() == [[0, t] for t in range(4)]  # 3-step episode: no sample
    assert r.samples([0])["action_k"][0].tolist() == want[0]
    assert r.samples([3])["action_k"][0].tolist() == want[3]
    assert S not in r.samples(np.arange(4))["action_k"][:, 2:].tolist()


def test_action_encoding():
    k = np.arange(25)
    np.testing.assert_array_equal(action_offsets(k, CFG), lattice.neighbour_offsets(CFG))
    rowmajor = [(dj, di) for di in range(-2, 3) for dj in range(-2, 3)]  # k = (dy + 2) * 5 + dx + 2
    assert action_offsets(k, CFG).tolist() == [list(o) for o in rowmajor]
    np.testing.assert_array_equal(offsets_to_actions(action_offsets(k)), k)
    x = encode_actions(k)
    assert x.shape == (25, 10) and set(np.unique(x)) == {-1.0, 1.0}
    assert (x[:, :5] == 1).sum(1).tolist() == [1] * 25 and (x[:, 5:] == 1).sum(1).tolist() == [1] * 25
    assert encode_actions(12).tolist() == [-1, -1, 1, -1, -1] * 2  # stay = (0, 0)
    np.testing.assert_array_equal(decode_actions(x), k)
    noisy = x + np.random.default_rng(0).normal(0, 0.3, x.shape).astype(np.float32)
    np.testing.assert_array_equal(decode_actions(noisy), k)
    np.testing.assert_array_equal(np.asarray(decode_actions(jnp.asarray(x))), k)
    kk = np.random.default_rng(1).integers(0, 25, (3, 8))
    np.testing.assert_array_equal(decode_actions(encode_actions(kk)), kk)
    with pytest.raises(DareError):
        offsets_to_actions([[3, 0]])


@pytest.mark.parametrize("radius", [1, 2, 3])
def test_jax_hop_decoding_is_the_numpy_codec(radius):
    """The JAX planner's decode (model.policy.decode_hops, under jit) and the NumPy codec
    (core.actions, used by the corpus and the onboard planner) agree on any vectors."""
    from dare_jax.model.policy import decode_hops

    d = 2 * radius + 1
    x = np.random.default_rng(radius).normal(0, 1, (64, 8, 2 * d)).astype(np.float32)
    x[0, 0] = 0.0  # all ties: the earliest index on both sides
    want = decode_actions(x, radius)
    got = np.asarray(jax.jit(decode_hops, static_argnums=1)(jnp.asarray(x), radius))
    assert got.dtype == np.int32 and want.dtype == np.int32
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(decode_actions(encode_actions(np.arange(d * d), radius), radius), np.arange(d * d))
    with pytest.raises(DareError):
        decode_actions(x, radius + 1)


def test_split_disjoint(tmp_path):
    v = is_val_episode(np.arange(20000), 0.05, seed=0)
    assert 0.04 < v.mean() < 0.06
    assert (v != is_val_episode(np.arange(20000), 0.05, seed=1)).any()
    d = write(tmp_path / "c", episodes(range(40), steps=3), shard_episodes=8)
    tr = CorpusReader(d, CFG, "train", val_fraction=0.25)
    va = CorpusReader(d, CFG, "val", val_fraction=0.25)
    t, vv = {e["index"] for e in tr.episodes}, {e["index"] for e in va.episodes}
    assert t.isdisjoint(vv) and t | vv == set(range(40)) and vv
    assert vv == set(np.nonzero(is_val_episode(np.arange(40), 0.25))[0].tolist())
    assert {int(i) for b in va.batches(4, epochs=1, drop_last=False) for i in b["episode"]} == vv


def test_batches_reproducible(tmp_path):
    d = write(tmp_path / "c", episodes(range(12), steps=[3 + i for i in range(12)]), shard_episodes=2)
    r = CorpusReader(d, CFG, split="all", cache_shards=2)

    def run(seed, **kw):
        return list(r.batches(7, epochs=2, seed=seed, buffer_shards=2, **kw))

    a, b, c = run(1), run(1), run(2)
    assert len(a) == len(b) == 2 * len(r) // 7
    for x, y in zip(a, b):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k])
    assert any((x["episode"] != y["episode"]).any() or (x["step"] != y["step"]).any() for x, y in zip(a, c))
    one = list(r.batches(7, epochs=1, seed=3, drop_last=False))
    got = sorted((int(e), int(s)) for x in one for e, s in zip(x["episode"], x["step"]))
    assert got == sorted(map(tuple, r.sample_index.tolist()))  # each sample exactly once
    ordered = list(r.batches(5, epochs=1, shuffle=False, drop_last=False))
    assert np.concatenate([x["episode"] for x in ordered]).tolist() == r.sample_index[:, 0].tolist()
    stream = r.batches(50)  # epochs=None: endless
    assert all(len(next(stream)["robot"]) == 50 for _ in range(5))


def test_bytes_per_step(tmp_path):
    cfg = EnvConfig()  # 25 x 25 = 625 slots, K = 25
    eps = [synthetic_episode(cfg, i, 74) for i in range(24)]
    nodes = np.mean([e["valid"].sum(1).mean() for e in eps])
    degree = np.mean([e["edges"].sum(-1)[e["valid"]].mean() for e in eps])
    assert 120 < nodes < 180 and 8 < degree < 20
    d = write(tmp_path / "c", eps, cfg=cfg, shard_episodes=8)
    info = corpus_info(d)
    print(f"\nbytes per step: {info['bytes_per_step']:.0f} ({nodes:.0f} valid nodes, {degree:.1f} edges each)")
    assert info["steps"] == 24 * 74 and info["bytes"] == sum(os.path.getsize(p) for p in d.iterdir())
    assert info["bytes_per_step"] <= 2048
