"""DARE as a planner (docs/semantics.md, "The DARE policy", Execution): receding horizon, one hop per step.

Each step: the robot belief feature of the new graph (the previous step's feature comes
from the planner state; the first step repeats its own), ``pred_horizon`` hops sampled by
DDIM (or DDPM) with noise keyed per episode. The hops are those of steps t-1 .. t+6 (docs/semantics.md,
"Training samples"), so the executed hop is token ``obs_horizon - 1`` (Chi et al.'s
``start = To - 1``); token 0 re-predicts the hop already taken. When the decoded hop is
not an edge of the robot's node, the neighbour whose direction best matches the next 3
predicted hops (weighted mean absolute angle, weights 3, 2, 1; "stay" hops carry no
direction and are left out) is taken instead. The predicted path from the current step on
(up to 7 hops, clipped to the lattice) is the drawn plan.

``votes`` > 1 (not in the paper; a test-time lever) samples that many hop sequences from
independent noise in one batched DDIM call and executes the hop most of them choose
(ties go to the earliest sample); the plan drawn is that of the first sample choosing it.
With ``pick`` "head" (not in the paper; a test-time lever) the executed hop is instead the
samples' hop that the model's hop head (the linear read-out ``ModelConfig.hop_loss`` trains
on the current belief feature) scores highest, ties to the earliest sample: the diffusion
proposes ``votes`` plans, the head chooses one, and that sample's plan is drawn. With
``pick`` "head-escape" the head chooses except on a node the robot stands on for the
``hot_after``-th time or more, where the majority does: the head's favourite hop, chosen
again and again on a belief that stops changing, can drive a loop.

``temperature`` (not in the paper; a test-time lever) scales the initial noise x_T of
DDIM: 1 is the trained sampler; below 1 draws the samples toward the model's mode, and 0
starts every sample from x_T = 0, so the DDIM plan is deterministic (``votes`` and the
seed then change nothing). Below 1 the robot sometimes circles (a deterministic sampler
repeats itself on a belief that stops changing), so ``hot_after`` N > 0 samples at
temperature 1, as trained, on a node the robot stands on for the N-th time or more.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from dare_jax.core.config import EnvConfig
from dare_jax.core.model_config import ModelConfig
from dare_jax.core.schedule import cosine_schedule
from dare_jax.core.weights import ordinal
from dare_jax.graph import lattice
from dare_jax.graph.observation import observe
from dare_jax.model.diffusion import as_epsilon, sample
from dare_jax.model.graph_batch import lattice_graph
from dare_jax.model.policy import DarePolicy, decode_hops  # noqa: F401 (re-exported)
from dare_jax.planners.base import PLAN_LEN, Planner


@struct.dataclass
class DareState:
    prev: jax.Array  # float32[d] belief feature of the previous step
    first: jax.Array  # bool no previous step yet
    key: jax.Array
    fallbacks: jax.Array  # int32 steps that needed the direction-matching fallback
    visits: jax.Array  # int32[n_nodes] times the robot stood on each lattice slot (at act)


def fallback_choice(hops: jax.Array, edges: jax.Array, cfg: EnvConfig) -> jax.Array:
    """Neighbour index best matching the first 3 hops' directions among the robot's edges."""
    off = jnp.asarray(lattice.neighbour_offsets(cfg), jnp.float32)  # [K, (dj, di)]
    ang = jnp.arctan2(off[:, 1], off[:, 0])
    moving = jnp.any(off != 0, -1)
    h = hops[:3]
    w = jnp.array([3.0, 2.0, 1.0]) * moving[h]
    diff = jnp.abs((ang[:, None] - ang[h][None, :] + jnp.pi) % (2 * jnp.pi) - jnp.pi)  # [K, 3]
    score = (diff * w).sum(-1) / jnp.maximum(w.sum(), 1e-9)
    ok = edges & moving
    k = jnp.argmin(jnp.where(ok, score, jnp.inf))
    return jnp.where(ok.any(), k, lattice.self_slot(cfg)).astype(jnp.int32)


def choose_hop(x: jax.Array, robot_edge: jax.Array, cfg: EnvConfig, obs_horizon: int):
    """(neighbour index to execute, hops from the current step on with it first, decoded ok).

    ``x`` [Tp, A] are the hops of steps t-1 .. t+Tp-2: the current step's is token
    ``obs_horizon - 1``."""
    hops = decode_hops(x, cfg.neighbour_radius)[obs_horizon - 1:]
    ok = robot_edge[hops[0]]
    k = jnp.where(ok, hops[0], fallback_choice(hops, robot_edge, cfg))
    return k, hops.at[0].set(k), ok


def majority(ks: jax.Array, n: int) -> jax.Array:
    """Index of the earliest of the samples whose choice ``ks`` (int[V] in 0..n-1) is most common."""
    counts = jnp.zeros(n, jnp.int32).at[ks].add(1)[ks]
    return jnp.argmax(counts == counts.max())


def plan_slots(robot: jax.Array, hops: jax.Array, cfg: EnvConfig, plan_len: int = PLAN_LEN) -> jax.Array:
    """Lattice slots along the predicted hops (stopping at the lattice edge), -1 padded."""
    off = jnp.asarray(lattice.neighbour_offsets(cfg))
    i0, j0 = jnp.divmod(robot, cfg.lattice_w)
    di = jnp.cumsum(off[hops, 1])
    dj = jnp.cumsum(off[hops, 0])
    i, j = i0 + di, j0 + dj
    inside = jnp.cumprod((i >= 0) & (i < cfg.lattice_h) & (j >= 0) & (j < cfg.lattice_w)).astype(bool)
    slots = jnp.where(inside, i * cfg.lattice_w + j, -1).astype(jnp.int32)
    out = jnp.full(plan_len, -1, jnp.int32)
    return out.at[: min(plan_len, slots.shape[0])].set(slots[:plan_len])


@functools.lru_cache(maxsize=None)
def make_dare(mc: ModelConfig, cfg: EnvConfig, sampler: str = "ddim", steps: int | None = None,
              votes: int = 1, temperature: float = 1.0, hot_after: int = 0, pick: str = "majority") -> Planner:
    """The DARE planner for a model config (weights come with ``Planner.with_params``)."""
    from dare_jax.core.errors import DareError
    from dare_jax.model.export import checked_sampler

    votes, temperature, hot_after, pick = checked_sampler(None, votes, temperature, hot_after, pick, mc)
    if mc.action_dim != 2 * (2 * cfg.neighbour_radius + 1):
        raise DareError(f"model action_dim {mc.action_dim} does not fit neighbour_radius {cfg.neighbour_radius}")
    steps = mc.ddim_steps if steps is None else int(steps)
    model = DarePolicy(mc)
    alphas = cosine_schedule(mc.diffusion_steps)["alphas_cumprod"]

    def encode(params, state):
        o = observe(state.graph, cfg)
        g = lattice_graph(o.node_features, o.node_mask, o.edge_mask, o.robot, cfg)
        return model.apply({"params": params}, g, method=DarePolicy.encode)[0], o

    def init(key, state, params):
        return DareState(prev=jnp.zeros(mc.d_model, jnp.float32), first=jnp.bool_(True), key=key,
                         fallbacks=jnp.int32(0), visits=jnp.zeros(cfg.n_nodes, jnp.int32))

    def act(ps: DareState, state, params):
        feat, o = encode(params, state)
        prev = jnp.where(ps.first, feat, ps.prev)
        cond = jnp.broadcast_to(jnp.stack([prev, feat])[None], (votes, 2, prev.shape[-1]))  # [V, To=2, d]
        key, k_s = jax.random.split(ps.key)
        shape = (votes, mc.pred_horizon, mc.action_dim)
        visits = ps.visits.at[o.robot].add(1)
        temp = jnp.float32(temperature)
        if hot_after:
            temp = jnp.where(visits[o.robot] >= hot_after, jnp.float32(1.0), temp)
        x_init = None if temperature == 1.0 else temp * jax.random.normal(jax.random.fold_in(k_s, 1), shape)

        def eps_fn(x, t):
            out = model.apply({"params": params}, x, jnp.full((votes,), t, jnp.int32), cond,
                              method=DarePolicy.predict_noise)
            return as_epsilon(out, x, t, alphas, mc.prediction)

        xs = sample(eps_fn, k_s, shape, mc.diffusion_steps, sampler, steps, x_init=x_init)
        if votes == 1:
            k, hops, ok = choose_hop(xs[0], o.robot_edge, cfg, mc.obs_horizon)
        else:
            ks, hops_v, oks = jax.vmap(lambda x: choose_hop(x, o.robot_edge, cfg, mc.obs_horizon))(xs)
            if pick == "majority":
                i = majority(ks, cfg.n_neighbours)
            else:  # the hop head's highest-scoring sample (argmax: ties to the earliest)
                i = jnp.argmax(model.apply({"params": params}, feat, method=DarePolicy.hop_logits)[ks])
                if pick == "head-escape":  # the majority's on a hot node
                    i = jnp.where(visits[o.robot] >= hot_after, majority(ks, cfg.n_neighbours), i)
            k, hops, ok = ks[i], hops_v[i], oks[i]
        target = o.robot_nbr[k]
        plan = plan_slots(o.robot, hops, cfg)
        return target, DareState(prev=feat, first=jnp.bool_(False), key=key,
                                 fallbacks=ps.fallbacks + (~ok).astype(jnp.int32), visits=visits), plan

    n_steps = steps if sampler == "ddim" else mc.diffusion_steps
    chooser = {"head": "the hop head", "head-escape": "the hop head (the majority on a hot node)"}.get(pick, "majority")
    vote = (f", {chooser} of {votes} samples" if votes > 1 else "") + \
        (f", temperature {temperature:g}" if temperature != 1.0 else "") + \
        (f" (1 from a node's {ordinal(hot_after)} visit)" if hot_after and temperature != 1.0 else "")
    return Planner("dare", init, act, uses_params=True,
                   description=f"DARE diffusion policy ({sampler}, "
                               f"{n_steps} step{'s' if n_steps != 1 else ''}{vote})")


def load_dare(weights: str, cfg: EnvConfig, sampler: str = "ddim", steps: int | None = None,
              votes: int | None = None, temperature: float | None = None,
              hot_after: int | None = None, load=None, pick: str | None = None) -> Planner:
    """A DARE planner with weights from an exported ``.npz`` (``load``: another reader of
    ``(path, cfg) -> (ModelConfig, params, manifest)``, e.g. ``dare_jax.train.weights.load_weights``
    for RUN folders); ``votes``, ``temperature``, ``hot_after`` and ``pick`` None take the file's
    recommendation (``export --votes --temperature --hot-after --pick``; 1, 1, 0 and "majority"
    for a RUN and older files)."""
    from dare_jax.model.export import checked_sampler, load_weights

    mc, params, manifest = (load or load_weights)(weights, cfg)
    votes, temperature, hot_after, pick = checked_sampler((manifest or {}).get("schedule"), votes, temperature,
                                                          hot_after, pick, mc)
    return make_dare(mc, cfg, sampler, steps, votes, temperature, hot_after, pick).with_params(params)
