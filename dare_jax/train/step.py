"""The train state and the jitted train step (data-parallel over a ``jax.sharding`` mesh).

A batch arrives as D packs (one per device, ``graph_batch.pack`` of its B/D samples' 2B/D
graphs, equal capacity) stacked on a leading axis, which the mesh shards; parameters and
optimiser state are replicated, so XLA all-reduces the gradients. Diffusion noise, diffusion
step and dropout are drawn per sample from ``fold_in(step key, global sample index)``, so
the step's result does not depend on how many devices share it (tested).

Runs that share shapes (a sweep over learning rate and seed) train together: every leaf of
the state carries a leading run axis R and the step is ``vmap``-ed over it, with one batch
for all runs.

Distillation (``TrainConfig.teacher_steps`` > 0) takes the same steps with another loss: a
teacher's weights (an argument of the step, shared by all runs) encode the observations,
its ``teacher_steps``-step DDIM sample from an initial noise is the target, and the model
(the student) samples from the same noise in its own ``ddim_steps``; the loss is the mean
squared difference. The encoder is frozen (its updates are zero), so the student is the
teacher's encoder with a few-step noise model; or, with ``TrainConfig.distill_features`` > 0
(a student with fewer encoder layers), the student encodes the observations itself, its
encoder trains, and the loss adds that weight times the relative squared error of its belief
features against the teacher's.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax
from flax import struct

from dare_jax.core.model_config import ModelConfig, TrainConfig
from dare_jax.core.schedule import cosine_schedule
from dare_jax.model.diffusion import as_epsilon, ddim_sample
from dare_jax.model.graph_batch import FlatGraph
from dare_jax.model.policy import DarePolicy, decode_hops, hop_radius


@struct.dataclass
class TrainState:
    step: jax.Array  # int32 updates done
    params: dict
    ema: dict
    opt_state: optax.OptState
    key: jax.Array  # the run's base key (dropout / noise keys are folded from it per step)
    lr: jax.Array  # float32 peak learning rate (a per-run hyper-parameter in sweeps)


def lr_shape(tc: TrainConfig):
    """Warm-up then cosine decay, peak 1 (the run's peak ``lr`` scales the updates)."""
    return optax.warmup_cosine_decay_schedule(0.0, 1.0, max(tc.warmup_steps, 1), max(tc.steps, tc.warmup_steps + 1))


def make_tx(tc: TrainConfig) -> optax.GradientTransformation:
    """AdamW (the paper: betas 0.9/0.95, weight decay 1e-3) on a unit-peak schedule; the peak
    learning rate multiplies the resulting update (AdamW's decoupled decay scales with the
    learning rate the same way), so it can differ per run inside one vmapped step. When
    distilling with a frozen encoder, its updates are zero (no decay either)."""
    parts = [optax.clip_by_global_norm(tc.grad_clip)] if tc.grad_clip > 0 else []
    parts.append(optax.adamw(lr_shape(tc), b1=tc.b1, b2=tc.b2, weight_decay=tc.weight_decay))
    tx = optax.chain(*parts)
    if tc.encoder_frozen:
        return optax.multi_transform({"train": tx, "frozen": optax.set_to_zero()}, frozen_encoder_labels)
    return tx


def frozen_encoder_labels(params: dict) -> dict:
    """``multi_transform`` labels: "frozen" for every encoder leaf, "train" for the rest."""
    return {part: jax.tree_util.tree_map(lambda _, f=(part == "encoder"): "frozen" if f else "train", sub)
            for part, sub in params.items()}


def ema_decay(step, power: float, max_decay: float):
    """diffusers' EMAModel: 1 - (1 + step) ** -power, clipped to [0, max] (0 at the first update)."""
    s = jnp.maximum(step.astype(jnp.float32), 0.0)
    return jnp.clip(1.0 - (1.0 + s) ** -power, 0.0, max_decay)


def init_state(params, tc: TrainConfig, key: jax.Array, lr: float | None = None) -> TrainState:
    return TrainState(step=jnp.int32(0), params=params, ema=jax.tree_util.tree_map(jnp.array, params),
                      opt_state=make_tx(tc).init(params), key=key,
                      lr=jnp.float32(tc.lr if lr is None else lr))


def per_sample_loss(mc: ModelConfig, params, pack: FlatGraph, actions, sample_keys, train: bool,
                    dtype=jnp.float32, draws: int = 1):
    """Loss of each sample of one pack: actions [b, Tp, A], sample_keys [b]. ``draws`` > 1:
    the mean over that many (diffusion step, noise) pairs per sample, one encoding shared
    (``TrainConfig.diffusion_batch``); 1 draws exactly as before the option existed. With
    ``mc.hop_loss`` > 0, plus that weight times the cross-entropy of the hop head's logits
    (from the current observation's feature) for the expert's current hop."""
    model = DarePolicy(mc, dtype)
    ac = jnp.asarray(cosine_schedule(mc.diffusion_steps)["alphas_cumprod"])
    feats = model.apply({"params": params}, pack, method=DarePolicy.encode)
    cond = feats.reshape(actions.shape[0], mc.obs_horizon, -1)
    shape = () if draws == 1 else (draws,)

    def one(a, c, key):
        k_t, k_n, k_d = jax.random.split(key, 3)
        k = jax.random.randint(k_t, shape, 0, mc.diffusion_steps)
        eps = jax.random.normal(k_n, shape + a.shape, a.dtype)
        x = jnp.sqrt(ac[k])[..., None, None] * a + jnp.sqrt(1 - ac[k])[..., None, None] * eps
        xs, ks = x.reshape((-1,) + a.shape), k.reshape(-1)
        cs = jnp.broadcast_to(c, (xs.shape[0],) + c.shape)
        pred = model.apply({"params": params}, xs, ks, cs, train, rngs={"dropout": k_d},
                           method=DarePolicy.predict_noise).reshape(x.shape)
        return jnp.mean((pred - (a if mc.prediction == "sample" else eps)) ** 2)

    losses = jax.vmap(one)(actions, cond, sample_keys)
    if mc.hop_loss > 0:
        logits = model.apply({"params": params}, cond[:, -1], method=DarePolicy.hop_logits)
        hop = decode_hops(actions[:, mc.obs_horizon - 1], hop_radius(mc))
        losses = losses + mc.hop_loss * optax.softmax_cross_entropy_with_integer_labels(logits, hop)
    return losses


def batch_loss(mc: ModelConfig, params, packs: FlatGraph, actions, key, train: bool = True, dtype=jnp.float32,
               draws: int = 1):
    """Mean loss over D packs [D, ...] with actions [D, b, Tp, A] (``draws``: ``per_sample_loss``)."""
    d, b = actions.shape[:2]
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(d * b)).reshape(d, b)
    losses = vmap_leading(lambda g, a, k: per_sample_loss(mc, params, g, a, k, train, dtype, draws),
                          (0, 0, 0))(packs, actions, keys)
    return losses.mean()


def sample_with(mc: ModelConfig, params, cond, x_init, steps: int, clip: bool = True):
    """The model's DDIM sample [b, Tp, A] in ``steps`` steps from the initial noise ``x_init``
    for conditions ``cond [b, To, d]`` (``clip=False``: x0 predictions unclipped, so a loss
    on the sample keeps its gradient where the prediction overshoots [-1, 1])."""
    model = DarePolicy(mc)
    ac = cosine_schedule(mc.diffusion_steps)["alphas_cumprod"]
    b = x_init.shape[0]

    def eps_fn(x, t):
        out = model.apply({"params": params}, x, jnp.full((b,), t, jnp.int32), cond, method=DarePolicy.predict_noise)
        return as_epsilon(out, x, t, ac, mc.prediction, clip)

    return ddim_sample(eps_fn, jax.random.key(0), x_init.shape, mc.diffusion_steps, steps, clip, x_init=x_init)


def distill_loss(mc: ModelConfig, tmc: ModelConfig, tc: TrainConfig, params, teacher, pack: FlatGraph,
                 sample_keys) -> jax.Array:
    """Loss of each sample of one pack [b] (``sample_keys [b]``): the squared difference of
    the student's ``mc.ddim_steps``-step sample and the teacher's (``tmc``, ``teacher``)
    ``tc.teacher_steps``-step one, both from the sample's initial noise: a standard normal
    draw scaled by a temperature uniform in [``tc.distill_temperature``, 1]. The student's
    sample is conditioned on the teacher's belief features when its encoder is frozen, else
    on its own, and the loss then adds ``tc.distill_features`` times their relative squared
    error (the mean squared difference over the mean square of the teacher's)."""
    b = sample_keys.shape[0]
    feats = jax.lax.stop_gradient(DarePolicy(tmc).apply({"params": teacher}, pack, method=DarePolicy.encode))
    cond = feats.reshape(b, tmc.obs_horizon, -1)
    own = cond
    if not tc.encoder_frozen:  # the student's own (trained) encoder conditions its sample
        mine = DarePolicy(mc).apply({"params": params}, pack, method=DarePolicy.encode)
        own = mine.reshape(cond.shape)
        scale = jnp.mean(cond ** 2, axis=(1, 2)) + 1e-6
        feature_err = jnp.mean((own - cond) ** 2, axis=(1, 2)) / scale

    def noise(key):
        k_z, k_s = jax.random.split(key)
        temp = jax.random.uniform(k_s, (), minval=tc.distill_temperature, maxval=1.0)
        return temp * jax.random.normal(k_z, (mc.pred_horizon, mc.action_dim), jnp.float32)

    z = jax.vmap(noise)(sample_keys)
    target = jax.lax.stop_gradient(sample_with(tmc, teacher, cond, z, tc.teacher_steps))
    pred = sample_with(mc, params, own, z, mc.ddim_steps, clip=False)
    loss = jnp.mean((pred - target) ** 2, axis=(1, 2))
    return loss if tc.encoder_frozen else loss + tc.distill_features * feature_err


def batch_distill_loss(mc: ModelConfig, tmc: ModelConfig, tc: TrainConfig, params, teacher, packs: FlatGraph, key):
    """Mean distillation loss over D packs [D, ...] (per-sample keys as ``batch_loss``)."""
    d, b = packs.robot.shape[0], packs.robot.shape[1] // mc.obs_horizon
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(d * b)).reshape(d, b)
    losses = vmap_leading(lambda g, k: distill_loss(mc, tmc, tc, params, teacher, g, k), (0, 0))(packs, keys)
    return losses.mean()


def train_step_single(mc: ModelConfig, tc: TrainConfig, state: TrainState, packs: FlatGraph, actions,
                      teacher=None, tmc: ModelConfig | None = None):
    key = jax.random.fold_in(state.key, state.step)
    dtype = jnp.dtype(tc.compute_dtype)
    if tmc is None:
        loss_fn = lambda p: batch_loss(mc, p, packs, actions, key, True, dtype, tc.diffusion_batch)  # noqa: E731
    else:
        loss_fn = lambda p: batch_distill_loss(mc, tmc, tc, p, teacher, packs, key)  # noqa: E731
    loss, grads = jax.value_and_grad(loss_fn)(state.params)
    updates, opt_state = make_tx(tc).update(grads, state.opt_state, state.params)
    updates = jax.tree_util.tree_map(lambda u: u * state.lr, updates)
    params = optax.apply_updates(state.params, updates)
    if tmc is not None and "hop" in params:  # a student keeps its teacher's hop head as it is (no decay)
        params = {**params, "hop": state.params["hop"]}
    decay = ema_decay(state.step, tc.ema_power, tc.ema_max)
    ema = jax.tree_util.tree_map(lambda e, p: decay * e + (1 - decay) * p, state.ema, params)
    if tmc is not None and tc.encoder_frozen:  # the frozen encoder's average is itself (exactly, not up to rounding)
        ema = {**ema, "encoder": params["encoder"]}
    if tmc is not None and "hop" in params:
        ema = {**ema, "hop": params["hop"]}
    metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads),
               "lr": state.lr * lr_shape(tc)(state.step)}
    return state.replace(step=state.step + 1, params=params, ema=ema, opt_state=opt_state), metrics


def vmap_leading(fn, in_axes):
    """``jax.vmap(fn, in_axes)`` over a leading axis (packs of the devices, runs of a
    sweep), except that a size-1 axis (one device, one run: the usual case) calls ``fn``
    on the squeezed arguments. The same function, but vmap over a size-1 axis batches
    every matmul, gather and segment sum of the model, which XLA's CPU backend ran ~1.35x
    slower, once for each such axis."""
    batched = jax.vmap(fn, in_axes=in_axes)

    def call(*args):
        sizes = {jax.tree_util.tree_leaves(a)[0].shape[0] for a, ax in zip(args, in_axes) if ax == 0}
        if sizes != {1}:
            return batched(*args)
        squeeze = [jax.tree_util.tree_map(lambda x: x[0], a) if ax == 0 else a for a, ax in zip(args, in_axes)]
        return jax.tree_util.tree_map(lambda x: x[None], fn(*squeeze))

    return call


@functools.lru_cache(maxsize=None)
def make_train_step(mc: ModelConfig, tc: TrainConfig, tmc: ModelConfig | None = None):
    """jit(vmap over runs) of one update: (state[R], packs[D], actions[D, b]) -> (state, metrics[R]);
    with a teacher's config ``tmc`` (distillation) the teacher's params follow: (state, packs,
    actions, teacher)."""
    if tmc is None:
        return jax.jit(vmap_leading(functools.partial(train_step_single, mc, tc), (0, None, None)),
                       donate_argnums=(0,))

    def fn(state, packs, actions, teacher):
        return train_step_single(mc, tc, state, packs, actions, teacher, tmc)

    return jax.jit(vmap_leading(fn, (0, None, None, None)), donate_argnums=(0,))


@functools.lru_cache(maxsize=None)
def make_eval_loss(mc: ModelConfig, tc: TrainConfig | None = None, tmc: ModelConfig | None = None):
    """jit(vmap over runs) of the validation loss with given params (no dropout, fixed key):
    (params[R], packs, actions, key) -> [R]; with a teacher (``tc``, ``tmc``), the
    distillation loss, and the teacher's params follow the key."""
    if tmc is None:
        def fn(params, packs, actions, key):
            return batch_loss(mc, params, packs, actions, key, train=False)

        return jax.jit(vmap_leading(fn, (0, None, None, None)))

    def dfn(params, packs, actions, key, teacher):
        return batch_distill_loss(mc, tmc, tc, params, teacher, packs, key)

    return jax.jit(vmap_leading(dfn, (0, None, None, None, None)))


def _pack_cond(mc: ModelConfig, params, g: FlatGraph, b: int):
    """Belief features [b, To, d] of one pack of b samples."""
    return DarePolicy(mc).apply({"params": params}, g, method=DarePolicy.encode).reshape(b, mc.obs_horizon, -1)


def _sampled_hits(mc: ModelConfig, params, cond, a, k):
    """Per token float[Tp]: the fraction of one pack's samples whose DDIM-sampled hop (the
    initial noise drawn from the key k) is the expert's."""
    radius = hop_radius(mc)
    x = sample_with(mc, params, cond, jax.random.normal(jax.random.split(k)[0], a.shape, jnp.float32),
                    mc.ddim_steps)
    return jnp.mean(decode_hops(x, radius) == decode_hops(a, radius), axis=0)


def _head_hits(mc: ModelConfig, params, cond, a):
    """The fraction of one pack's samples whose hop head's most likely slot, from the current
    observation's feature, is the expert's current hop."""
    logits = DarePolicy(mc).apply({"params": params}, cond[:, -1], method=DarePolicy.hop_logits)
    return jnp.mean(jnp.argmax(logits, -1) == decode_hops(a[:, mc.obs_horizon - 1], hop_radius(mc)))


def token_accuracy(mc: ModelConfig, params, packs: FlatGraph, actions, key):
    """Per predicted token float[Tp]: the fraction of samples (D packs [D, ...], actions
    [D, b, Tp, A]) whose DDIM-sampled hop is the expert's."""
    d, b = actions.shape[:2]

    def one(g, a, k):
        return _sampled_hits(mc, params, _pack_cond(mc, params, g, b), a, k)

    return vmap_leading(one, (0, 0, 0))(packs, actions, jax.random.split(key, d)).mean(0)


def hop_accuracy(mc: ModelConfig, params, packs: FlatGraph, actions, key):
    """Open-loop agreement with the expert: the fraction of samples whose DDIM-sampled hop
    for the current step (token To - 1) is the expert's. Validation loss says little about
    this (the epsilon loss is dominated by the noise levels where the condition hardly
    matters), so training logs both."""
    return token_accuracy(mc, params, packs, actions, key)[mc.obs_horizon - 1]


def head_accuracy(mc: ModelConfig, params, packs: FlatGraph, actions):
    """The hop head's open-loop agreement with the expert (``mc.hop_loss`` > 0): the fraction
    of samples (D packs [D, ...], actions [D, b, Tp, A]) whose most likely neighbour slot,
    from the current observation's feature, is the expert's current hop."""
    b = actions.shape[1]
    return vmap_leading(lambda g, a: _head_hits(mc, params, _pack_cond(mc, params, g, b), a),
                        (0, 0))(packs, actions).mean(0)


def validation_accuracies(mc: ModelConfig, params, packs: FlatGraph, actions, key):
    """(``hop_accuracy``, ``head_accuracy``) from one encoding of each pack; the head's is NaN
    for a model without the head."""
    d, b = actions.shape[:2]

    def one(g, a, k):
        cond = _pack_cond(mc, params, g, b)
        head = _head_hits(mc, params, cond, a) if mc.hop_loss > 0 else jnp.float32(jnp.nan)
        return _sampled_hits(mc, params, cond, a, k)[mc.obs_horizon - 1], head

    hop, head = vmap_leading(one, (0, 0, 0))(packs, actions, jax.random.split(key, d))
    return hop.mean(0), head.mean(0)


@functools.lru_cache(maxsize=None)
def make_eval_hops(mc: ModelConfig):
    """jit(vmap over runs) of ``validation_accuracies``."""
    return jax.jit(vmap_leading(functools.partial(validation_accuracies, mc), (0, None, None, None)))
