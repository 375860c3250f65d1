"""Probabilistic greedy set cover (TARE Local and the ground-truth planner).

A try repeatedly samples a candidate viewpoint with probability proportional to the
number of still-uncovered frontiers it covers, marks those covered, until nothing
coverable is left or ``max_viewpoints`` are chosen. Tries are independent (vmap).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def greedy_cover(key: jax.Array, cover: jax.Array, candidate: jax.Array, max_viewpoints: int,
                 weights: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """One try. ``cover`` bool[U, F] (candidate u covers frontier f), ``candidate`` bool[U].

    ``weights`` float[F] (default 1): a frontier's weight in the sampling probability
    (for merged frontier groups). Returns (chosen bool[U], complete: everything coverable got covered).
    """
    u, f = cover.shape
    w = jnp.ones(f, jnp.float32) if weights is None else weights.astype(jnp.float32)
    cover = cover & candidate[:, None]
    coverable = cover.any(0)

    def body(i, carry):
        chosen, covered = carry
        rem = (cover & ~covered[None, :]).astype(jnp.float32) @ w  # [U]
        any_left = rem.sum() > 0
        k = jax.random.categorical(jax.random.fold_in(key, i), jnp.where(rem > 0, jnp.log(rem), -jnp.inf))
        chosen = chosen.at[k].set(chosen[k] | any_left)
        covered = covered | (cover[k] & any_left)
        return chosen, covered

    chosen, covered = jax.lax.fori_loop(0, max_viewpoints, body,
                                        (jnp.zeros(u, jnp.bool_), ~coverable))
    return chosen, covered.all()
