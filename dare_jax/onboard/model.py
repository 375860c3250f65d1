"""NumPy forward passes of the DARE policy (``dare_jax.model``), float32, no JAX.

- ``Encoder``: the graph encoder over the valid nodes only (compacted rows): neighbour
  attention scores as one dense ``Q K^T`` product read at the edges (padded per row),
  softmax over each node's edges, then the robot cross-attention layer;
- ``NoiseModel``: Chi et al.'s transformer. Condition token 0 (sinusoid of the step) goes
  through the condition MLP once per timestep at load; cross-attention over the 3
  condition tokens is folded into two small matrices per layer (``Wq K^T`` and ``V Wo``),
  so a denoising step streams only the self-attention and FFN weights;
- ``ddim_sample``: diffusers' DDIM (eta 0, x0 clipped to [-1, 1], "leading" spacing),
  with an optional explicit initial noise.

Parameters are the Flax tree (``read_weights`` + ``unflatten``): Dense kernels [in, out],
LayerNorm ``scale``/``bias`` with epsilon 1e-6, exact (erf) GELU, Mish, ReLU. Each
LayerNorm's scale and bias are folded into the Dense layer(s) that read it.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from dare_jax.core.model_config import ModelConfig
from dare_jax.core.schedule import ddim_timesteps

F32 = np.float32
LN_EPS = 1e-6
NEG = F32(-1e9)


# ---- elementwise functions -------------------------------------------------------------------

class _Interp:
    """Piecewise-linear table of a smooth function on [lo, hi] (clamped outside), float64."""

    def __init__(self, fn, lo: float, hi: float, per_unit: int):
        n = int(round((hi - lo) * per_unit)) + 1
        grid = lo + np.arange(n, dtype=np.float64) / per_unit
        self.y = np.array([fn(g) for g in grid], np.float64)
        self.d = np.append(np.diff(self.y), 0.0)
        self.lo, self.per_unit, self.top = lo, float(per_unit), float(n - 1)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        t = np.multiply(x, self.per_unit, dtype=np.float64)
        t -= self.lo * self.per_unit
        np.clip(t, 0.0, self.top, out=t)
        i = t.astype(np.intp)
        t -= i
        out = self.d[i]
        out *= t
        out += self.y[i]
        return out


# erf: linear interpolation every 1/2048 on [-6, 6] (error <= 0.97 h^2 / 8 = 3e-8; erf(6) = 1 in float64)
_ERF = _Interp(math.erf, -6.0, 6.0, 2048)


def erf(x) -> np.ndarray:
    """Error function (float64 result, absolute error < 1e-7)."""
    return _ERF(np.asarray(x))


# standard normal CDF Phi on knots every 1/1024 in [-9, 9], float32: x * 1024 and its floor are
# exact in float32, so the knot and the fraction are exact (Phi error < 1e-7)
_PHI_UNIT, _PHI_LO = 1024, 9
_phi = _Interp(lambda v: 0.5 * math.erfc(-v / math.sqrt(2.0)), -_PHI_LO, _PHI_LO, _PHI_UNIT)
# each knot's (value, step) side by side: one gather reads both
_PHI_TABLE = np.ascontiguousarray(np.stack([_phi.y, _phi.d], -1).astype(F32))
del _phi


def gelu(x: np.ndarray) -> np.ndarray:
    """Exact GELU ``x * Phi(x)`` (as ``jax.nn.gelu(approximate=False)``), float32."""
    u = np.multiply(x, F32(_PHI_UNIT), dtype=F32)
    fl = np.floor(u)
    u -= fl
    i = fl.astype(np.intp)
    i += _PHI_LO * _PHI_UNIT
    # beyond +-9 the index clips to the table's ends, where Phi is 0 / 1 and its step 0
    knot = np.take(_PHI_TABLE, i, axis=0, mode="clip")
    out = knot[..., 1] * u
    out += knot[..., 0]
    out *= x
    return out


def mish(x: np.ndarray) -> np.ndarray:
    return (x * np.tanh(np.logaddexp(F32(0), x))).astype(F32)


@functools.lru_cache(maxsize=8)
def _mean_vector(d: int) -> np.ndarray:
    return np.full((d, 1), 1.0 / d, F32)


def normalize(x: np.ndarray) -> np.ndarray:
    """LayerNorm without its scale and bias (folded into the next Dense): float32.
    (Row means as products with a 1/d vector: fewer NumPy calls on small arrays.)"""
    m = _mean_vector(x.shape[-1])
    c = x - x @ m
    var = np.square(c) @ m
    var += F32(LN_EPS)
    np.sqrt(var, out=var)
    c /= var
    return c


def layer_norm(x: np.ndarray, p: dict) -> np.ndarray:
    return normalize(x) * p["scale"] + p["bias"]


def fold_norm(norm: dict, kernel: np.ndarray, bias: np.ndarray | None = None):
    """``LN(x) @ W + b == normalize(x) @ W' + b'`` with W' = scale[:, None] W, b' = bias W + b."""
    k = (norm["scale"].astype(np.float64)[:, None] * kernel).astype(F32)
    b = norm["bias"].astype(np.float64) @ kernel
    if bias is not None:
        b = b + bias
    return np.ascontiguousarray(k), b.astype(F32)


def dense(x: np.ndarray, p: dict) -> np.ndarray:
    y = x @ p["kernel"]
    if "bias" in p:
        y += p["bias"]
    return y


def sinusoidal(t, dim: int) -> np.ndarray:
    """diffusion_policy's SinusoidalPosEmb (sin half, then cos half), float32."""
    half = dim // 2
    f = np.exp(np.arange(half, dtype=F32) * F32(-(math.log(10000.0) / (half - 1)))).astype(F32)
    a = np.asarray(t, F32)[..., None] * f
    return np.concatenate([np.sin(a), np.cos(a)], -1).astype(F32)


def _softmax_rows(s: np.ndarray, axis: int = -1) -> np.ndarray:
    s -= s.max(axis, keepdims=True)
    np.exp(s, out=s)
    s /= s.sum(axis, keepdims=True)
    return s


def as_float32_tree(tree):
    if isinstance(tree, dict):
        return {k: as_float32_tree(v) for k, v in tree.items()}
    return np.ascontiguousarray(np.asarray(tree, F32))


def _blocks(width: int, unit: int) -> int:
    """How many equal column blocks of about ``unit`` to split ``width`` into."""
    nb = max(1, width // max(unit, 1))
    while width % nb:
        nb -= 1
    return nb


# ---- encoder ---------------------------------------------------------------------------------

class Encoder:
    """The graph encoder on one compacted graph: ``feats [n, F]``, ``nbr [n, K]`` (row of
    neighbour k, n = none), ``edge [n, K]`` bool, ``robot`` row -> belief feature ``[d]``."""

    def __init__(self, params: dict, mc: ModelConfig):
        p = as_float32_tree(params)
        self.mc = mc
        self.d, self.heads = mc.d_model, mc.enc_heads
        self.embed = p["embed"]
        self.layers = []
        for i in range(mc.enc_layers):
            lp = p[f"layer{i}"]
            a = lp["attn"]
            att_scale = 1.0 / math.sqrt(self.d // self.heads)  # folded into the queries
            qkv, qkv_b = fold_norm(lp["norm1"], np.concatenate(
                [a["query"]["kernel"] * att_scale, a["key"]["kernel"], a["value"]["kernel"]], 1))
            fc1, fc1_b = fold_norm(lp["norm2"], lp["ffn"]["fc1"]["kernel"], lp["ffn"]["fc1"]["bias"])
            self.layers.append({"qkv": qkv, "qkv_b": qkv_b, "out": a["out"]["kernel"],
                                "fc1": fc1, "fc1_b": fc1_b, "fc2": lp["ffn"]["fc2"]})
        # layer 0 reads normalize(embed(feats)): an affine map of the 5 features divided by the
        # row's std, so its q/k/v projection is a [F, 3d] product of the features
        we = self.embed["kernel"].astype(np.float64)
        be = self.embed["bias"].astype(np.float64)
        q0 = self.layers[0]["qkv"].astype(np.float64)
        self.qkv0 = ((we - we.mean(1, keepdims=True)) @ q0).astype(F32)
        self.qkv0_b = ((be - be.mean()) @ q0).astype(F32)
        ca = p["cross_attn"]
        q, q_b = fold_norm(p["cross_norm1"], ca["query"]["kernel"])
        k, k_b = fold_norm(p["cross_norm1"], ca["key"]["kernel"])
        v, v_b = fold_norm(p["cross_norm1"], ca["value"]["kernel"])
        fc1, fc1_b = fold_norm(p["cross_norm2"], p["cross_ffn"]["fc1"]["kernel"], p["cross_ffn"]["fc1"]["bias"])
        self.cross = {"q": q, "q_b": q_b, "k": k, "k_b": k_b, "v": v, "v_b": v_b, "out": ca["out"]["kernel"],
                      "fc1": fc1, "fc1_b": fc1_b, "fc2": p["cross_ffn"]["fc2"]}

    def __call__(self, feats: np.ndarray, nbr: np.ndarray, edge: np.ndarray, robot: int) -> np.ndarray:
        feats = np.asarray(feats, F32)
        att = self.attention_layout(np.asarray(nbr), np.asarray(edge, bool), feats.shape[0])
        h = dense(feats, self.embed)
        for i, lp in enumerate(self.layers):
            if i == 0:
                c = h - np.add.reduce(h, -1, keepdims=True) * F32(1.0 / self.d)
                std = np.sqrt(np.add.reduce(c * c, -1, keepdims=True) * F32(1.0 / self.d) + F32(LN_EPS))
                qkv = feats @ self.qkv0
                qkv += self.qkv0_b
                qkv /= std
            else:
                qkv = normalize(h) @ lp["qkv"]
            qkv += lp["qkv_b"]
            h += self._neighbour_attention(qkv, lp, att)
            f = normalize(h) @ lp["fc1"]
            f += lp["fc1_b"]
            np.maximum(f, 0, out=f)
            h += dense(f, lp["fc2"])
        return self._robot(h, int(robot))

    @staticmethod
    def attention_layout(nbr: np.ndarray, edge: np.ndarray, n: int) -> dict:
        """Edges (row, col) as flat indices into the dense [n, n] score matrix, padded to the
        largest degree D and laid out slot-major [D, n] (entry (p, r): row r's p-th edge), so
        the softmax reduces over a leading axis (NumPy reduces a short last axis ~10x slower);
        padding points at the row's self entry and is masked."""
        valid = np.logical_and(edge, nbr < n)
        rank = np.cumsum(valid, axis=1)  # [n, K]: a row's edges counted in slot order
        deg = rank[:, -1]
        if n == 0 or deg.min() == 0:
            raise ValueError("encoder: every node needs at least its self edge")
        idx = np.flatnonzero(valid)  # row-major: grouped by row
        rows = idx // valid.shape[1]
        cols = nbr.reshape(-1)[idx]
        pos = rank.reshape(-1)[idx] - 1
        dmax = int(deg.max())
        at = pos * n + rows
        flat = rows * n + cols
        pad = np.empty((dmax, n), np.int64)
        pad[...] = np.arange(0, n * (n + 1), n + 1)  # self entry r * n + r
        pad.reshape(-1)[at] = flat
        bias = np.full((dmax, n), NEG, F32)
        bias.reshape(-1)[at] = 0.0
        return {"pad": pad, "bias": bias, "flat": flat, "at": at}

    def _neighbour_attention(self, qkv, lp, att):
        n, d, nh = qkv.shape[0], self.d, self.heads
        dh = d // nh
        q = qkv[:, :d].reshape(n, nh, dh).transpose(1, 0, 2)
        kt = qkv[:, d:2 * d].reshape(n, nh, dh).transpose(1, 2, 0)
        v = qkv[:, 2 * d:].reshape(n, nh, dh).transpose(1, 0, 2)
        s = np.take((q @ kt).reshape(nh, n * n), att["pad"], axis=1)  # [H, D, n]
        s += att["bias"]
        p = _softmax_rows(s, axis=1).reshape(nh, -1)
        dense_p = np.zeros((nh, n * n), F32)
        dense_p[:, att["flat"]] = np.take(p, att["at"], axis=1)
        o = (dense_p.reshape(nh, n, n) @ v).transpose(1, 0, 2).reshape(n, d)
        return o @ lp["out"]

    def _robot(self, h, robot):
        """Cross-attention of the robot's row over all rows, keys and values folded: scores
        are ``x @ (Wk q)`` and the output projects the attention-weighted mean of ``x``."""
        c = self.cross
        d, nh = self.d, self.heads
        dh = d // nh
        x = normalize(h)
        r = h[robot]
        q = (x[robot] @ c["q"] + c["q_b"]).reshape(nh, dh) * F32(1.0 / math.sqrt(dh))
        u = np.einsum("ihd,hd->ih", c["k"].reshape(d, nh, dh), q)  # [d, H]
        s = x @ u
        s += np.einsum("hd,hd->h", c["k_b"].reshape(nh, dh), q)
        p = _softmax_rows(s, axis=0)  # [n, H]
        xbar = p.T @ x  # [H, d]
        o = np.einsum("hi,ihd->hd", xbar, c["v"].reshape(d, nh, dh)) + c["v_b"].reshape(nh, dh)
        r = r + o.reshape(d) @ c["out"]
        f = normalize(r) @ c["fc1"] + c["fc1_b"]
        np.maximum(f, 0, out=f)
        return (r + dense(f, c["fc2"])).astype(F32)


# ---- noise model -----------------------------------------------------------------------------

def masks(t_actions: int, t_obs: int) -> tuple[np.ndarray, np.ndarray]:
    """(causal mask [T, T], memory mask [T, 1 + To]); True = may attend (as ``model.noise``)."""
    t = np.arange(t_actions)[:, None]
    return np.arange(t_actions)[None, :] <= t, t >= (np.arange(1 + t_obs)[None, :] - 1)


class NoiseModel:
    """``eps(x [Tp, A], t, tables)`` for one sample; ``tables = prepare(cond [To, d], ts)``
    once per planning call (it reuses buffers: one set of tables is live at a time)."""

    def __init__(self, params: dict, mc: ModelConfig):
        p = as_float32_tree(params)
        self.mc = mc
        self.d, self.heads = mc.noise_d, mc.noise_heads
        self.p = p
        causal, memory = masks(mc.pred_horizon, mc.obs_horizon)
        self.self_bias = np.where(causal, F32(0), NEG).astype(F32)  # [T, T]
        self.mem_bias = np.where(memory, F32(0), NEG).astype(F32)  # [T, S]
        self.head, self.head_b = fold_norm(p["ln_f"], p["head"]["kernel"], p["head"]["bias"])
        self.layers = []
        d = self.d
        cross = {n: [] for n in ("q", "q_b", "k", "k_b", "v", "v_b", "o", "o_b")}  # per layer, stacked below
        for i in range(mc.noise_layers):
            lp = p[f"layer{i}"]
            sa, ca = lp["self_attn"], lp["cross_attn"]
            # stacked [blocks, in, out] weights: several narrow products of the 8 action tokens
            # stream the weights ~2x faster than one wide product (OpenBLAS, small M)
            qkv, qkv_b = (list(a) for a in zip(*(fold_norm(lp["norm1"], sa[n]["kernel"], sa[n]["bias"])
                                                 for n in ("query", "key", "value"))))
            att_scale = F32(1.0 / math.sqrt(d // self.heads))  # folded into the queries
            qkv[0], qkv_b[0] = qkv[0] * att_scale, qkv_b[0] * att_scale
            cq, cq_b = fold_norm(lp["norm2"], ca["query"]["kernel"], ca["query"]["bias"])
            for n, w in (("q", cq.reshape(d, self.heads, -1)), ("q_b", cq_b.reshape(self.heads, -1)),
                         ("k", ca["key"]["kernel"]), ("k_b", ca["key"]["bias"]),
                         ("v", ca["value"]["kernel"]), ("v_b", ca["value"]["bias"]),
                         ("o", ca["out"]["kernel"].reshape(self.heads, -1, d)), ("o_b", ca["out"]["bias"])):
                cross[n].append(w)
            nb = _blocks(mc.noise_ffn, d)
            c = mc.noise_ffn // nb
            fc1, fc1_b = fold_norm(lp["norm3"], lp["fc1"]["kernel"], lp["fc1"]["bias"])
            self.layers.append({
                "qkv": np.ascontiguousarray(np.stack(qkv)), "qkv_b": np.stack(qkv_b)[:, None, :],
                "out": sa["out"],
                "fc1": np.ascontiguousarray(fc1.reshape(d, nb, c).transpose(1, 0, 2)),
                "fc1_b": fc1_b.reshape(nb, 1, c),
                "fc2": np.ascontiguousarray(lp["fc2"]["kernel"].reshape(nb, c, d)),
                "fc2_b": lp["fc2"]["bias"]})
        # the cross-attention weights of all layers stacked [L, ...]: one fold for every layer
        self.cross = {n: np.ascontiguousarray(np.stack(ws)) for n, ws in cross.items()}
        self._step_cache: dict[tuple, tuple] = {}

    # memory tokens: mlp(token + cond_pos), token 0 = sinusoid(t), tokens 1.. = obs embeddings
    def _memory(self, tokens: np.ndarray, slots: slice) -> np.ndarray:
        p = self.p
        ct = tokens + p["cond_pos_emb"][0, slots]
        return dense(mish(dense(ct, p["cond_fc1"])), p["cond_fc2"])

    def _fold(self, mem: np.ndarray):
        """Cross-attention of the action tokens over memory tokens ``mem [S, d]`` folded, for
        every layer at once, to ``scores = normalize(h) @ a + c`` (a [L, d, H, S], c [L, H, S])
        and ``out = p @ b`` (b [L, H, S, d])."""
        x = self.cross
        nl, _, nh, dh = x["q"].shape
        s = mem.shape[0]
        k = (mem @ x["k"] + x["k_b"][:, None]).reshape(nl, s, nh, dh)
        v = (mem @ x["v"] + x["v_b"][:, None]).reshape(nl, s, nh, dh)
        scale = F32(1.0 / math.sqrt(dh))
        kt = k.transpose(0, 2, 3, 1)  # [L, H, dh, S]
        a = (x["q"].transpose(0, 2, 1, 3) @ kt).transpose(0, 2, 1, 3) * scale  # [L, d, H, S]
        c = (x["q_b"][:, :, None, :] @ kt)[:, :, 0] * scale  # [L, H, S]
        # the output bias, split over the heads' softmax weights (each head's sum to 1)
        b = v.transpose(0, 2, 1, 3) @ x["o"] + (x["o_b"] / F32(nh))[:, None, None, :]  # [L, H, S, d]
        return a, c, b

    def step_tables(self, ts) -> tuple:
        """Folded tables [nt, L, ...] with condition token 0 filled in for each timestep of
        ``ts`` (cached; ``prepare`` fills in the observation tokens)."""
        key = tuple(int(t) for t in ts)
        if key not in self._step_cache:
            d, nh, nl = self.d, self.heads, len(self.layers)
            s = 1 + self.mc.obs_horizon
            a = np.zeros((len(key), nl, d, nh, s), F32)
            c = np.zeros((len(key), nl, nh, s), F32)
            b = np.zeros((len(key), nl, nh, s, d), F32)
            mem0 = self._memory(sinusoidal(np.array(key), d), slice(0, 1))  # [nt, d]
            for ti in range(len(key)):
                a[ti, ..., :1], c[ti, ..., :1], b[ti, :, :, :1] = self._fold(mem0[ti:ti + 1])
            self._step_cache[key] = (key, a, c, b)
        return self._step_cache[key]

    def prepare(self, cond: np.ndarray, ts) -> dict:
        """Tables for denoising at timesteps ``ts`` with condition ``cond`` float32[To, d_enc]:
        ``{t: [(a [d, H*S], c [H, S], b [H*S, d]) per layer]}``."""
        key, a, c, b = self.step_tables(ts)
        to = cond.shape[0]
        mem = self._memory(dense(np.asarray(cond, F32), self.p["cond_obs_emb"]), slice(1, 1 + to))
        a[..., 1:], c[..., 1:], b[:, :, :, 1:] = self._fold(mem)
        d, nl = self.d, len(self.layers)
        hs = c.shape[-1] * c.shape[-2]
        cm = c[:, :, None] + self.mem_bias[None, None, :, None, :]  # [nt, L, T, H, S]: + memory mask
        return {t: [(a[ti, li].reshape(d, hs), cm[ti, li], b[ti, li].reshape(hs, d)) for li in range(nl)]
                for ti, t in enumerate(key)}

    def eps(self, x: np.ndarray, t: int, tables: dict) -> np.ndarray:
        """Predicted noise float32[..., Tp, A] for noisy actions ``x [Tp, A]`` or a batch of
        them ``[V, Tp, A]`` (one condition; the samples' rows go through each product
        together) at step ``t`` (``tables`` from ``prepare`` with ``t`` among its timesteps)."""
        p = self.p
        d, nh = self.d, self.heads
        dh = d // nh
        x = np.asarray(x, F32)
        lead, tp = x.shape[:-2], x.shape[-2]
        nv = math.prod(lead)
        rows = nv * tp
        h = dense(x.reshape(rows, -1), p["input_emb"])  # [V * T, d], sample-major
        h = (h.reshape(nv, tp, d) + p["pos_emb"][0, :tp]).reshape(rows, d)
        s_mem = 1 + self.mc.obs_horizon
        sb = self.self_bias[:tp, :tp]
        for lp, (a, cm, b) in zip(self.layers, tables[int(t)]):
            # causal self-attention within each sample (queries pre-scaled by 1 / sqrt(dh))
            qkv = normalize(h) @ lp["qkv"]  # [3, V * T, d]
            qkv += lp["qkv_b"]
            q = qkv[0].reshape(nv, tp, nh, dh).transpose(0, 2, 1, 3)
            k = qkv[1].reshape(nv, tp, nh, dh).transpose(0, 2, 3, 1)
            v = qkv[2].reshape(nv, tp, nh, dh).transpose(0, 2, 1, 3)
            s = q @ k
            s += sb
            o = (_softmax_rows(s) @ v).transpose(0, 2, 1, 3).reshape(rows, d)
            h += dense(o, lp["out"])
            # cross-attention over the condition tokens, folded (bias and mask in cm, out bias in b)
            s = (normalize(h) @ a).reshape(nv, tp, nh, s_mem)
            s += cm[:tp]
            h += _softmax_rows(s).reshape(rows, nh * s_mem) @ b
            # FFN
            f = normalize(h) @ lp["fc1"]  # [blocks, V * T, c]
            f += lp["fc1_b"]
            h += (gelu(f) @ lp["fc2"]).sum(0)
            h += lp["fc2_b"]
        out = normalize(h) @ self.head
        out += self.head_b
        return out.reshape(*lead, tp, -1)


# ---- sampler ---------------------------------------------------------------------------------

def ddim_sample(eps_fn, alphas_cumprod: np.ndarray, steps: int, shape=None, noise: np.ndarray | None = None,
                rng: np.random.Generator | None = None, clip: bool = True, timesteps: np.ndarray | None = None,
                ) -> np.ndarray:
    """DDIM, eta 0 (as ``dare_jax.model.diffusion.ddim_sample``); ``eps_fn(x, t)``.

    The start is ``noise`` when given, else a standard normal draw of ``shape`` from ``rng``.
    ``timesteps``: ``ddim_timesteps(len(alphas_cumprod), steps)`` when the caller holds them.
    """
    ac = np.asarray(alphas_cumprod, F32)
    k = ac.shape[0]
    ts = ddim_timesteps(k, steps) if timesteps is None else timesteps
    ratio = k // steps
    if noise is not None:
        x = np.array(noise, F32)
    else:
        rng = rng if rng is not None else np.random.default_rng()
        x = rng.standard_normal(shape, dtype=F32)
    one = F32(1)
    for t in ts.tolist():
        e = eps_fn(x, t)
        a_t = ac[t]
        a_prev = ac[t - ratio] if t - ratio >= 0 else one
        x0 = (x - np.sqrt(one - a_t) * e) / np.sqrt(a_t)
        if clip:
            np.clip(x0, -1.0, 1.0, out=x0)
        x = (np.sqrt(a_prev) * x0 + np.sqrt(max(one - a_prev, F32(0))) * e).astype(F32)
    return x


class Policy:
    """Encoder + noise model + DDIM from exported arrays (``unflatten``-ed) and the schedule."""

    def __init__(self, params: dict, mc: ModelConfig, alphas_cumprod, ddim_steps: int | None = None):
        self.mc = mc
        self.encoder = Encoder(params["encoder"], mc)
        self.noise = NoiseModel(params["noise"], mc)
        # the hop head (ModelConfig.hop_loss): logits of the robot's neighbour slots from its feature
        self.hop = as_float32_tree(params["hop"]) if "hop" in params else None
        self.alphas_cumprod = np.asarray(alphas_cumprod, F32)
        self.ddim_steps = int(ddim_steps or mc.ddim_steps)
        self.timesteps = ddim_timesteps(self.alphas_cumprod.shape[0], self.ddim_steps)
        self.noise.step_tables(self.timesteps)

    def hop_logits(self, feat: np.ndarray) -> np.ndarray:
        """The hop head's logits float32[(2r + 1)^2] of the neighbour slots for a belief feature [d]."""
        return dense(np.asarray(feat, F32), self.hop)

    def sample(self, cond: np.ndarray, noise: np.ndarray | None = None,
               rng: np.random.Generator | None = None, votes: int | None = None) -> np.ndarray:
        """Denoised actions float32[Tp, A] for ``cond [To, d]``, or ``votes`` of them
        [votes, Tp, A] denoised together from independent noise (``noise`` of that shape,
        else drawn from ``rng``; the condition's tables are built once)."""
        tables = self.noise.prepare(cond, self.timesteps)
        shape = (self.mc.pred_horizon, self.mc.action_dim) if votes is None else \
            (int(votes), self.mc.pred_horizon, self.mc.action_dim)
        if noise is not None:
            noise = np.asarray(noise, F32).reshape(shape)
        ac = self.alphas_cumprod

        def eps(x, t):
            out = self.noise.eps(x, t, tables)
            if self.mc.prediction == "sample":  # x0 prediction (dare_jax.model.diffusion.as_epsilon)
                out = ((x - np.sqrt(ac[t]) * np.clip(out, -1.0, 1.0)) / np.sqrt(F32(1) - ac[t])).astype(F32)
            return out

        return ddim_sample(eps, ac, self.ddim_steps, shape, noise, rng, timesteps=self.timesteps)

