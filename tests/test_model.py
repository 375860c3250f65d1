"""The DARE policy: gather-form attention vs a dense masked reference, layouts, samplers."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dare_jax.data.reader import CorpusReader
from dare_jax.model import graph_batch as GB
from dare_jax.model import layers
from dare_jax.core.model_config import ModelConfig, preset
from dare_jax.model.diffusion import ddim_sample, ddpm_sample
from dare_jax.model.encoder import GraphEncoder
from dare_jax.model.policy import DarePolicy, count_params, init_params
from dare_jax.core.schedule import cosine_schedule, ddim_timesteps
from tests.helpers import TINY, experiment

MC, _ = preset("test")


@pytest.fixture(scope="module")
def batch(tiny_corpus):
    r = CorpusReader(tiny_corpus, TINY, "all")
    return next(r.batches(6, seed=3))


def _pack(batch, capacity=None):
    return GB.as_flat_graph(GB.pack(batch["node_features"], batch["node_mask"], batch["edge_mask"],
                                    batch["robot"], TINY, capacity=capacity, bucket=64))


def _ln(x, p, eps=1e-6):
    m = x.mean(-1, keepdims=True)
    v = ((x - m) ** 2).mean(-1, keepdims=True)
    return (x - m) / jnp.sqrt(v + eps) * p["scale"] + p["bias"]


def _dense_encoder(p, g: GB.FlatGraph, mc: ModelConfig):
    """The authors' form: dense attention over all rows with a [C, C] adjacency mask."""
    c = g.feats.shape[0]
    adj = jnp.zeros((c + 1, c + 1), bool).at[jnp.arange(c)[:, None], g.nbr].set(g.edge)[:c, :c]
    hd = mc.d_model // mc.enc_heads

    def mha(pa, q_in, kv_in, mask):
        q = (q_in @ pa["query"]["kernel"]).reshape(-1, mc.enc_heads, hd)
        k = (kv_in @ pa["key"]["kernel"]).reshape(-1, mc.enc_heads, hd)
        v = (kv_in @ pa["value"]["kernel"]).reshape(-1, mc.enc_heads, hd)
        s = jnp.einsum("qhd,khd->hqk", q, k) / math.sqrt(hd)
        s = jnp.where(mask[None], s, -1e9)
        o = jnp.einsum("hqk,khd->qhd", jax.nn.softmax(s, -1), v).reshape(-1, mc.d_model)
        return o @ pa["out"]["kernel"]

    def ffn(pf, x):
        return jax.nn.relu(x @ pf["fc1"]["kernel"] + pf["fc1"]["bias"]) @ pf["fc2"]["kernel"] + pf["fc2"]["bias"]

    h = g.feats @ p["embed"]["kernel"] + p["embed"]["bias"]
    for i in range(mc.enc_layers):
        pl = p[f"layer{i}"]
        y = _ln(h, pl["norm1"])
        h = h + mha(pl["attn"], y, y, adj)
        h = h + ffn(pl["ffn"], _ln(h, pl["norm2"]))
    r = h[g.robot]
    same = (g.graph[None, :] == jnp.arange(g.n_graphs)[:, None]) & g.valid[None, :]
    r = r + mha(p["cross_attn"], _ln(r, p["cross_norm1"]), _ln(h, p["cross_norm1"]), same)
    return r + ffn(p["cross_ffn"], _ln(r, p["cross_norm2"]))


def test_pack_is_symmetric_and_complete(batch):
    d = GB.pack(batch["node_features"], batch["node_mask"], batch["edge_mask"], batch["robot"], TINY, bucket=64)
    assert GB.check_symmetric(d["nbr"])
    assert d["valid"].sum() == batch["node_mask"].sum()
    assert d["edge"].sum() == (batch["edge_mask"] & batch["node_mask"][..., None]).sum()
    with pytest.raises(Exception, match="do not fit"):
        GB.pack(batch["node_features"], batch["node_mask"], batch["edge_mask"], batch["robot"], TINY, capacity=10)


@pytest.mark.parametrize("attention", ["gather", "band"])
def test_neighbour_attention_equals_dense_masked_reference(batch, attention):
    g = _pack(batch)
    params = init_params(MC, jax.random.key(0), g)
    enc = params["encoder"]
    # under jit: one compile each instead of an eager dispatch of every op (minutes on 2 cores)
    got = jax.jit(lambda p: GraphEncoder(MC, attention).apply({"params": p}, g))(enc)
    want = jax.jit(lambda p: _dense_encoder(p, g, MC))(enc)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-5, rtol=1e-5)
    # and the gradients of both forms agree (the gather's custom transpose, the band's blocks)
    loss = lambda p: (GraphEncoder(MC, attention).apply({"params": p}, g) ** 2).sum()  # noqa: E731
    ga, gb = jax.jit(jax.grad(loss))(enc), jax.jit(jax.grad(lambda p: (_dense_encoder(p, g, MC) ** 2).sum()))(enc)
    for x, y in zip(jax.tree_util.tree_leaves(ga), jax.tree_util.tree_leaves(gb)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=1e-4, rtol=1e-3)


def test_padding_and_layout_invariance(batch):
    g = _pack(batch)
    params = init_params(MC, jax.random.key(1), g)["encoder"]
    enc = lambda gg: np.asarray(GraphEncoder(MC).apply({"params": params}, gg))  # noqa: E731
    base = enc(g)
    np.testing.assert_allclose(enc(_pack(batch, capacity=g.feats.shape[0] + 256)), base, atol=1e-6)
    # one graph at a time in the lattice layout (the rollout's form), invalid slots included
    f, m, e, r = (batch[k].reshape((-1,) + batch[k].shape[2:]) for k in ("node_features", "node_mask", "edge_mask", "robot"))
    for i in range(0, len(r), 3):
        lg = GB.lattice_graph(jnp.asarray(f[i]), jnp.asarray(m[i]), jnp.asarray(e[i]), jnp.asarray(r[i]), TINY)
        np.testing.assert_allclose(enc(lg)[0], base[i], atol=1e-5)


def test_gather_gradient_is_the_exact_transpose(batch):
    g = _pack(batch)
    x = jax.random.normal(jax.random.key(2), (g.feats.shape[0], 3))
    ct = jax.random.normal(jax.random.key(3), g.nbr.shape + (3,))
    plain = lambda x: (layers._pad_row(x)[g.nbr] * ct).sum()  # noqa: E731
    ours = lambda x: (layers.neighbour_gather(x, g.nbr) * ct).sum()  # noqa: E731
    np.testing.assert_allclose(np.asarray(jax.grad(ours)(x)), np.asarray(jax.grad(plain)(x)), atol=1e-5)


def test_paper_config_size():
    mc, _ = preset("paper")
    g = GB.as_flat_graph(GB.pack(np.zeros((2, TINY.n_nodes, 5), np.float32),
                                 np.eye(1, TINY.n_nodes, dtype=bool).repeat(2, 0), np.zeros((2, TINY.n_nodes, 25), bool),
                                 np.zeros(2, np.int32), TINY, bucket=32))
    shapes = jax.eval_shape(lambda: init_params(mc, jax.random.key(0), g))
    n = count_params(shapes)
    assert 12.5e6 < n < 13.1e6, n  # the paper's 12.8 M


def test_schedule_and_timesteps():
    s = cosine_schedule(100)
    ab = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    assert abs(s["betas"][0] - (1 - ab(0.01) / ab(0))) < 1e-7
    assert s["betas"].max() <= 0.999 and np.all(np.diff(s["alphas_cumprod"]) < 0)
    assert ddim_timesteps(100, 10).tolist() == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]


@pytest.mark.parametrize("method", ["ddpm", "ddim"])
def test_samplers_recover_x0_with_an_oracle(method):
    """With the exact noise of a known clean sample, both samplers land on it."""
    k = 50
    ac = jnp.asarray(cosine_schedule(k)["alphas_cumprod"])
    x0 = jnp.asarray(np.random.default_rng(0).uniform(-0.9, 0.9, (3, 8, 10)), jnp.float32)

    def oracle(x, t):
        return (x - jnp.sqrt(ac[t]) * x0) / jnp.sqrt(1 - ac[t])

    key = jax.random.key(0)
    out = ddpm_sample(oracle, key, x0.shape, k) if method == "ddpm" else ddim_sample(oracle, key, x0.shape, k, 10)
    np.testing.assert_allclose(np.asarray(out), np.asarray(x0), atol=1e-4)


@pytest.mark.parametrize("method", ["ddpm", "ddim"])
def test_sample_prediction_is_turned_into_epsilon(method):
    """prediction="sample": a model that outputs the clean sample itself lands on it, in
    JAX and in the NumPy onboard sampler."""
    from dare_jax.model.diffusion import as_epsilon
    from dare_jax.onboard.model import ddim_sample as np_ddim

    k = 50
    ac = cosine_schedule(k)["alphas_cumprod"]
    x0 = np.random.default_rng(1).uniform(-0.9, 0.9, (3, 8, 10)).astype(np.float32)
    assert np.allclose(as_epsilon(x0, x0, 3, ac, "epsilon"), x0)

    def model(x, t):
        return as_epsilon(jnp.asarray(x0), x, t, ac, "sample")

    key = jax.random.key(0)
    out = ddpm_sample(model, key, x0.shape, k) if method == "ddpm" else ddim_sample(model, key, x0.shape, k, 10)
    np.testing.assert_allclose(np.asarray(out), x0, atol=1e-4)
    if method == "ddim":
        got = np_ddim(lambda x, t: np.asarray(model(jnp.asarray(x), t)), ac, 10, x0.shape,
                      rng=np.random.default_rng(0))
        np.testing.assert_allclose(got, x0, atol=1e-4)


def test_noise_model_is_causal_in_actions(batch):
    g = _pack(batch)
    params = init_params(MC, jax.random.key(4), g)
    model = DarePolicy(MC)
    cond = jax.random.normal(jax.random.key(5), (2, 2, MC.d_model))
    x = jax.random.normal(jax.random.key(6), (2, 8, 10))
    k = jnp.array([3, 7])
    f = lambda x: model.apply({"params": params}, x, k, cond, method=DarePolicy.predict_noise)  # noqa: E731
    y0 = f(x)
    y1 = f(x.at[:, 5:].set(0.0))  # later action tokens do not change earlier outputs
    np.testing.assert_allclose(np.asarray(y1[:, :5]), np.asarray(y0[:, :5]), atol=1e-6)
    assert not np.allclose(np.asarray(y1[:, 5:]), np.asarray(y0[:, 5:]))


def test_train_variants_attention_forms_equal_the_band_form(batch):
    """experiments/train_variants.py times rearrangements of the band attention (the softmax's
    division moved past the value product, windows built per block, a boolean mask) as the
    same function: each gives the band form's output and gradients, and a window too narrow
    for the neighbours is refused rather than timed."""
    tv = experiment("train_variants")
    d = GB.pack(batch["node_features"], batch["node_mask"], batch["edge_mask"], batch["robot"], TINY, bucket=64)
    block, c = GB.band_block(TINY), d["feats"].shape[0]
    bias = layers.band_bias(jnp.asarray(d["band"]))
    rng = np.random.default_rng(0)
    q, k, v, w = (jnp.asarray(rng.normal(size=(c, 2, 8)).astype(np.float32)) for _ in range(4))
    # the loss reads the graph's rows only, as the model does: a padding row has no neighbours,
    # and its uniform output's gradient depends on the form (zero through a boolean mask)
    w = w * jnp.asarray(d["valid"])[:, None, None]
    forms = {"division moved": lambda q, k, v: tv.folded(q, k, v, bias),
             "per-block windows": tv.windowed(d["nbr"], d["edge"], block, block),
             "boolean mask": tv.windowed(d["nbr"], d["edge"], block, block, boolean=True)}

    def value_and_grads(f):
        return jax.jit(jax.value_and_grad(lambda q, k, v: jnp.sum(f(q, k, v) * w), argnums=(0, 1, 2)))(q, k, v)

    want, want_g = value_and_grads(lambda q, k, v: layers.band_attention(q, k, v, bias))
    for name, f in forms.items():
        got, got_g = value_and_grads(f)
        np.testing.assert_allclose(float(got), float(want), rtol=1e-5, err_msg=name)
        for a, b in zip(got_g, want_g):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5, rtol=1e-4, err_msg=name)
    with pytest.raises(ValueError, match="beyond"):
        tv.windowed(d["nbr"], d["edge"], block, 0)
