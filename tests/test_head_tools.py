"""The hop head's open-loop tools: experiments/head_accuracy.py (the diffusion's and the head's
agreement with the expert) and experiments/head_probe.py (read-outs of other shapes fit on
the frozen encoder's features)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dare_jax.train.loop import RunSpec, train
from tests.helpers import experiment

# a short run of the test preset with the hop head (its losses need not be good: the tools
# are checked against their own definitions, not against a level of accuracy)
SETTINGS = {"val_every": 4, "ckpt_every": 4, "log_every": 2, "rollout_every": 0, "val_batches": 1,
            "batch_size": 4, "hop_loss": 0.5}


@pytest.fixture(scope="module")
def head_run(tiny_corpus, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("head") / "run"
    train("test", [tiny_corpus], [RunSpec(out, 0, 1e-3)], steps=4, overrides=SETTINGS, progress=False)
    return out


def test_head_accuracy_counts_the_heads_argmax_against_the_expert(head_run, tiny_corpus, capsys):
    """The head's accuracy is that of its most likely hop over the same held-out samples,
    recomputed here from the exported head and features; same seed, same line."""
    import jax
    import jax.numpy as jnp

    from dare_jax.core.actions import decode_actions
    from dare_jax.data.reader import CorpusReader
    from dare_jax.model.graph_batch import FlatGraph
    from dare_jax.model.policy import DarePolicy
    from dare_jax.train.data import pack_batch
    from dare_jax.train.loop import corpus_config, read_run_config
    from dare_jax.train.weights import load_run_params

    ha = experiment("head_accuracy")
    res = ha.accuracies(head_run, [tiny_corpus], n=16, seed=3)
    assert res["samples"] == 16 and res["step"] == 4
    assert ha.accuracies(head_run, [tiny_corpus], n=16, seed=3) == res
    cfg, _ = corpus_config([tiny_corpus])
    mc, params, _ = load_run_params(head_run, cfg, which="latest")
    reader = CorpusReader([tiny_corpus], cfg, "val", read_run_config(head_run)[1].val_fraction, pad_end=True)
    b = reader.samples(np.random.default_rng(3).choice(len(reader), 16, replace=False))
    packs, actions = pack_batch(b, cfg, 1, 32)
    g = FlatGraph(**jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), packs))
    feats = DarePolicy(mc).apply({"params": params}, g, method=DarePolicy.encode)
    current = np.asarray(feats).reshape(16, mc.obs_horizon, -1)[:, -1]
    logits = np.asarray(DarePolicy(mc).apply({"params": params}, jnp.asarray(current), method=DarePolicy.hop_logits))
    hop = decode_actions(np.asarray(actions[0])[:, mc.obs_horizon - 1])
    assert res["head_hop_accuracy"] == pytest.approx(np.mean(logits.argmax(1) == hop), abs=1e-4)
    assert 0 <= res["diffusion_hop_accuracy"] <= 1
    assert ha.main([str(head_run), str(tiny_corpus), "--n", "0"]) == 1
    assert ha.main([str(head_run), str(tiny_corpus), "--n", "100000"]) == 1
    assert "fewer than --n 100000" in capsys.readouterr().err


def test_head_probe_fits_read_outs_and_keeps_its_features(head_run, tiny_corpus, tmp_path, monkeypatch):
    """Each read-out fits its training samples (a few dozen samples, many steps: near all
    right), the run's own head is scored over the robot's edges, and ``features`` serves a
    rerun of the same settings without encoding again."""
    hp = experiment("head_probe")
    kept = tmp_path / "features.npz"
    res = hp.probe(head_run, [tiny_corpus], n_train=32, n_val=32, steps=200, hidden=16, features=kept)
    assert res["train_samples"] == res["val_samples"] == 32 and res["step"] == 4
    for kind in ("linear", "mlp", "pointer"):
        assert res[kind]["train"] >= 0.9, (kind, res)
        assert 0 <= res[kind]["val"] <= 1
    with np.load(kept) as z:
        head = np.where(z["val_edge"], z["val_head"], -np.inf).argmax(-1)
        assert res["trained_head"] == pytest.approx(np.mean(head == z["val_label"]), abs=1e-4)
        assert z["val_edge"][np.arange(32), z["val_label"]].all()  # the expert's hop is an edge

    def no_encoding(*a, **k):
        raise AssertionError("encoded again")

    monkeypatch.setattr(hp, "extract", no_encoding)
    assert hp.probe(head_run, [tiny_corpus], n_train=32, n_val=32, steps=200, hidden=16, features=kept) == res
    with pytest.raises(AssertionError, match="encoded again"):  # other settings: encoded again
        hp.probe(head_run, [tiny_corpus], n_train=32, n_val=32, steps=200, hidden=16, seed=1, features=kept)
