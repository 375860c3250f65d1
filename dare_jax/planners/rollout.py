"""Batched episodes: a loop over steps, ``vmap`` over episodes, any planner.

``rollout``: the loop is a ``lax.while_loop`` that ends when every episode is done or the
step cap is reached (a done episode idles at no cost to its result, but its slot computes
until the batch's longest episode ends). ``stream``: many episodes through a fixed number
of slots, a slot refilled with the next episode as soon as its own ends. For the
ground-truth planner on a CPU, streaming is measured slower than batches
(docs/experiments/demos-slot-refill.md): an ended slot costs most of a running one, and
episodes at different stages make each vmapped step as long as its slowest slot.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dare_jax.core.config import EnvConfig
from dare_jax.env import env as E
from dare_jax.graph.record import empty, record
from dare_jax.planners.base import Planner


@struct.dataclass
class Trace:
    """Per-step record of a rollout, leading axes [T, B]; row t is after step t + 1."""

    node: jax.Array  # int32 robot's slot after the step
    plan: jax.Array  # int32[plan_len] planned path chosen at the step
    done: jax.Array  # bool
    accepted: jax.Array  # bool the planner's action was an edge (or the episode was done)
    graph: dict | None = None  # with record_graph: the graph BEFORE the step as a compact record
    #                            (``graph.record``) and the hop's neighbour index "action" (int16)


def reset_batch(keys, free, start, cfg: EnvConfig):
    return jax.vmap(lambda k, f, s: E.reset(k, f, s, cfg))(keys, free, start)


def _one_step(planner: Planner, cfg: EnvConfig, record_graph: bool, params, state, pstate):
    if planner.uses_params:
        target, pstate, plan = planner.act(pstate, state, params)
    else:
        target, pstate, plan = planner.act(pstate, state)
    new, ok = E.step(state, target, cfg)
    graph = None
    if record_graph:
        g = state.graph
        k, _ = E.edge_slot(g, state.node, target, cfg)
        graph = {**record(g), "action": k.astype(jnp.int16)}
    return new, pstate, Trace(node=new.node, plan=plan, done=new.done, accepted=ok | state.done, graph=graph)


def rollout(planner: Planner, keys: jax.Array, free: jax.Array, start: jax.Array,
            cfg: EnvConfig, n_steps: int, record: bool = False, record_graph: bool = False):
    """Run ``planner`` on a batch of maps for at most ``n_steps`` steps.

    ``keys`` int PRNG keys [B] (one per episode: env and planner keys are split from it).
    Returns (final EnvState batch, Trace [n_steps, B] when ``record`` else None);
    ``record_graph`` (implies ``record``) also keeps each step's graph for demonstrations.
    A learned planner's ``params`` travel as a traced argument (see ``planners.base``).
    """
    return _rollout(planner, _params(planner), keys, free, start, cfg, n_steps, record, record_graph)


def _params(planner: Planner):
    if planner.uses_params and planner.params is None:
        from dare_jax.core.errors import DareError

        raise DareError(f"planner {planner.name!r} has no weights loaded")
    return planner.params if planner.uses_params else None


def compile_rollout(planner: Planner, keys: jax.Array, free: jax.Array, start: jax.Array, cfg: EnvConfig,
                    n_steps: int):
    """``rollout`` compiled ahead of time for these shapes (benchmarks time compile and run
    apart): returns ``run(keys, free, start) -> (final EnvState batch, None)``."""
    params = _params(planner)
    compiled = _rollout.lower(planner, params, keys, free, start, cfg, n_steps).compile()
    return lambda k, f, s: compiled(params, k, f, s)


def _start(planner: Planner, params, keys: jax.Array, free: jax.Array, start: jax.Array, cfg: EnvConfig):
    """Fresh env and planner states of a batch: each key split into an env key and a planner key."""
    k_env, k_plan = jax.vmap(lambda k: tuple(jax.random.split(k)))(keys)
    states = reset_batch(k_env, free, start, cfg)
    if planner.uses_params:
        pstates = jax.vmap(planner.init, in_axes=(0, 0, None))(k_plan, states, params)
    else:
        pstates = jax.vmap(planner.init)(k_plan, states)
    return states, pstates


def _empty_trace(planner: Planner, cfg: EnvConfig, n: int, b: int, record_graph: bool) -> Trace:
    graph0 = None
    if record_graph:
        graph0 = {**empty(cfg, (n, b)), "action": jnp.zeros((n, b), jnp.int16)}
    return Trace(node=jnp.zeros((n, b), jnp.int32), plan=jnp.full((n, b, planner.plan_len), -1, jnp.int32),
                 done=jnp.ones((n, b), jnp.bool_), accepted=jnp.ones((n, b), jnp.bool_), graph=graph0)


def _steps(planner: Planner, cfg: EnvConfig, record_graph: bool, params, states, pstates, trace, n, go):
    """At most ``n`` batched steps while ``go(states)``; with a ``trace``, row t records step
    t + 1. Returns (steps taken, states, planner states, trace)."""
    step = jax.vmap(functools.partial(_one_step, planner, cfg, record_graph, params))

    def cond(carry):
        t, states, _, _ = carry
        return (t < n) & go(states)

    def body(carry):
        t, states, pstates, trace = carry
        states, pstates, row = step(states, pstates)
        if trace is not None:
            trace = jax.tree_util.tree_map(lambda buf, x: buf.at[t].set(x), trace, row)
        return t + 1, states, pstates, trace

    return jax.lax.while_loop(cond, body, (jnp.int32(0), states, pstates, trace))


@functools.partial(jax.jit, static_argnames=("planner", "cfg", "n_steps", "record", "record_graph"))
def _rollout(planner: Planner, params, keys: jax.Array, free: jax.Array, start: jax.Array,
             cfg: EnvConfig, n_steps: int, record: bool = False, record_graph: bool = False):
    record = record or record_graph
    states, pstates = _start(planner, params, keys, free, start, cfg)
    trace0 = _empty_trace(planner, cfg, n_steps, free.shape[0], record_graph) if record else None
    t, states, _, trace = _steps(planner, cfg, record_graph, params, states, pstates, trace0, n_steps,
                                 lambda s: ~jnp.all(s.done))
    if record:
        # rows after the loop ended: episodes stayed where they were
        last = jnp.where(jnp.arange(n_steps)[:, None] < t, trace.node, states.node[None, :])
        trace = trace.replace(node=last)
    return states, trace


# ---- episodes streamed through batch slots ------------------------------------------------------

@functools.partial(jax.jit, static_argnames=("planner", "cfg"))
def _start_jit(planner: Planner, params, keys, free, start, cfg: EnvConfig):
    return _start(planner, params, keys, free, start, cfg)


@functools.partial(jax.jit, static_argnames=("planner", "cfg", "chunk", "record_graph"))
def _advance(planner: Planner, params, states, pstates, active, n, cfg: EnvConfig, chunk: int, record_graph: bool):
    """At most ``n`` (<= ``chunk``) steps of every slot, until an active slot's episode ends
    (its slot is refilled before the next call; at the call no active slot is done)."""
    trace0 = _empty_trace(planner, cfg, chunk, active.shape[0], record_graph)
    return _steps(planner, cfg, record_graph, params, states, pstates, trace0, n,
                  lambda s: ~jnp.any(active & s.done))


@jax.jit
def _put(j, new, old):
    """``old`` with slot ``j`` replaced by the one-episode batch ``new``."""
    def one(a, b):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(one(jax.random.key_data(a), jax.random.key_data(b)),
                                            impl=jax.random.key_impl(a))
        return jax.lax.dynamic_update_index_in_dim(b, a[0], j, 0)

    return jax.tree_util.tree_map(one, new, old)


FINAL_FIELDS = ("start", "distance", "steps", "done", "refused", "overflow")


def stream(planner: Planner, setup, n: int, cfg: EnvConfig, n_steps: int, batch: int, chunk: int = 16,
           record_graph: bool = True):
    """Episodes 0..n-1 through ``batch`` slots: a slot whose episode ends (done, or the step
    cap ``n_steps``) takes the next episode at once, so no slot idles while episodes remain
    (``rollout`` runs a batch until its longest episode ends). ``setup(positions)`` gives the
    (keys, free, start) of those episodes, as ``rollout`` takes them.

    An episode's result is that of ``rollout`` on its own key, map and start (a slot does not
    see the others; tested), so which slot runs it does not matter. The steps run on the
    device until an episode ends (at most ``chunk`` at a time); the freed slot takes a fresh
    episode, reset alone. Yields, as episodes end
    (in a fixed order: by step, then slot), ``(i, final, trace)``: the episode's position,
    its final ``FINAL_FIELDS`` as NumPy scalars and its ``Trace`` rows (one per step called,
    NumPy, leading axis the episode's steps; ``rollout``'s rows for that episode).
    """
    params = _params(planner)
    if n == 0:
        return
    queue = iter(range(n))
    slot = np.array([next(queue, -1) for _ in range(batch)])
    age = np.zeros(batch, np.int64)
    pending: list[list] = [[] for _ in range(batch)]
    first = np.where(slot >= 0, slot, slot[0])  # slots with no episode run a copy of the first
    states, pstates = _start_jit(planner, params, *setup(first), cfg)
    while (slot >= 0).any():
        active = slot >= 0
        m = int(min(chunk, (n_steps - age[active]).min()))
        t, states, pstates, rows = _advance(planner, params, states, pstates, jnp.asarray(active), jnp.int32(m),
                                            cfg, chunk, record_graph)
        t = int(t)
        rows = jax.tree_util.tree_map(lambda x: np.asarray(x)[:t], rows)  # sliced on the host: no op per t
        age[active] += t
        final = {k: np.asarray(getattr(states, k)) for k in FINAL_FIELDS}
        ended = []
        for j in np.flatnonzero(active):
            pending[j].append(jax.tree_util.tree_map(lambda x: x[:, j], rows))
            if final["done"][j] or age[j] >= n_steps:
                trace = jax.tree_util.tree_map(lambda *x: np.concatenate(x), *pending[j])
                yield int(slot[j]), {k: v[j] for k, v in final.items()}, trace
                pending[j], age[j] = [], 0
                slot[j] = next(queue, -1)
                if slot[j] >= 0:
                    ended.append(j)
        for j in ended:  # a fresh episode in each freed slot (a reset of one episode, not of the batch)
            new = _start_jit(planner, params, *setup(slot[j:j + 1]), cfg)
            states, pstates = _put(jnp.int32(j), new, (states, pstates))
