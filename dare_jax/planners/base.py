"""The planner interface shared by the classical baselines, the ground-truth planner and DARE.

A planner is two pure functions on one environment (batched by ``jax.vmap``):

- ``init(key, state) -> pstate``: its own state (a pytree; ``()`` when it keeps none);
- ``act(pstate, state) -> (target, pstate, plan)``: the next node slot (a neighbour of the
  robot's node; replanning every step, one hop per step), its new state, and the planned
  path as node slots ``int32[plan_len]`` padded with -1 (for plots and GIFs).

A learned planner carries its weights in ``params`` (excluded from equality and hashing):
its ``init``/``act`` then take them as a last argument, ``init(key, state, params)`` and
``act(pstate, state, params)``, and the rollout passes them as a traced argument, so one
compiled rollout serves every checkpoint of the same model config.

``dare_jax.planners.rollout`` drives any planner over a batch of episodes with ``lax.scan``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

PLAN_LEN = 16  # planned-path slots kept per step for visualisation


@dataclasses.dataclass(frozen=True)
class Planner:
    name: str
    init: Callable[[jax.Array, Any], Any]
    act: Callable[[Any, Any], tuple[jax.Array, Any, jax.Array]]
    plan_len: int = PLAN_LEN
    description: str = ""
    params: Any = dataclasses.field(default=None, compare=False, hash=False, repr=False)
    uses_params: bool = False
    # raised when the planner's choices for the same keys change (its random draws): a
    # demonstration corpus records it and resumes only with the version that started it
    version: int = 1

    def with_params(self, params) -> "Planner":
        return dataclasses.replace(self, params=params)


def path_to(pred: jax.Array, target: jax.Array, root: jax.Array, plan_len: int) -> jax.Array:
    """Node slots from the node after ``root`` to ``target`` along ``pred``, padded with -1.

    Longer paths keep their first ``plan_len`` hops (the drawn plan; the hop taken is
    always the first). ``target`` < 0 or == ``root`` gives an all -1 plan.
    """
    n_max = pred.shape[0]

    def cond(c):
        node, i, _ = c
        return (node >= 0) & (node != root) & (i < n_max)

    def body(c):
        node, i, chain = c
        return pred[node], i + 1, chain.at[i].set(node)

    _, count, chain = jax.lax.while_loop(
        cond, body, (target.astype(jnp.int32), jnp.int32(0), jnp.full(n_max, -1, jnp.int32)))
    idx = count - 1 - jnp.arange(plan_len)  # chain holds target ... first hop
    return jnp.where(idx >= 0, chain[jnp.clip(idx, 0, n_max - 1)], -1).astype(jnp.int32)


def no_state(key, state):
    return ()
