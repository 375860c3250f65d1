"""Samplers over the shared schedule: DDPM (the authors') and DDIM, as ``lax.scan``s.

Both follow diffusers' schedulers with epsilon prediction and the predicted clean sample
clipped to [-1, 1]: DDPM with the "fixed_small" variance, DDIM (eta = 0 by default) with
"leading" timestep spacing and alpha_prod = 1 past the last step. Pure functions of
``(eps_fn, key, shape)``; ``eps_fn(x, k)`` predicts the noise for a batch at step ``k``.
``x_init`` (optional, of ``shape``) replaces the initial noise draw (the rest of the key
stream is unchanged), so another implementation can be fed identical noise.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from dare_jax.core.schedule import cosine_schedule, ddim_timesteps


def as_epsilon(out: jax.Array, x: jax.Array, t, alphas_cumprod, prediction: str = "epsilon",
               clip: bool = True) -> jax.Array:
    """The noise-model output as epsilon: itself, or (``prediction="sample"``) the epsilon
    that makes the clipped x0 prediction exact: (x - sqrt(a_t) clip(x0)) / sqrt(1 - a_t)
    (``clip=False``: the raw x0 prediction, e.g. for a loss that needs its gradient)."""
    if prediction == "epsilon":
        return out
    a_t = jnp.asarray(alphas_cumprod)[t]
    x0 = jnp.clip(out, -1.0, 1.0) if clip else out
    return (x - jnp.sqrt(a_t) * x0) / jnp.sqrt(1 - a_t)


def _start(k0, shape, x_init):
    if x_init is None:
        return jax.random.normal(k0, shape, jnp.float32)
    x = jnp.asarray(x_init, jnp.float32)
    if x.shape != tuple(shape):
        raise ValueError(f"x_init has shape {x.shape}, expected {tuple(shape)}")
    return x


def _x0(x, eps, a_t, clip):
    x0 = (x - jnp.sqrt(1 - a_t) * eps) / jnp.sqrt(a_t)
    return jnp.clip(x0, -1.0, 1.0) if clip else x0


def ddpm_sample(eps_fn: Callable, key: jax.Array, shape, k_steps: int, clip: bool = True,
                x_init: jax.Array | None = None) -> jax.Array:
    s = cosine_schedule(k_steps)
    ac = jnp.asarray(s["alphas_cumprod"])
    k0, key = jax.random.split(key)
    x = _start(k0, shape, x_init)
    ts = jnp.arange(k_steps - 1, -1, -1, dtype=jnp.int32)
    keys = jax.random.split(key, k_steps)

    def body(x, inp):
        t, kk = inp
        eps = eps_fn(x, t)
        a_t = ac[t]
        a_prev = jnp.where(t > 0, ac[jnp.maximum(t - 1, 0)], 1.0)
        cur_a = a_t / a_prev
        cur_b = 1 - cur_a
        x0 = _x0(x, eps, a_t, clip)
        mean = (jnp.sqrt(a_prev) * cur_b / (1 - a_t)) * x0 + (jnp.sqrt(cur_a) * (1 - a_prev) / (1 - a_t)) * x
        var = jnp.maximum((1 - a_prev) / (1 - a_t) * cur_b, 1e-20)
        noise = jax.random.normal(kk, shape, jnp.float32)
        return mean + jnp.where(t > 0, jnp.sqrt(var), 0.0) * noise, None

    x, _ = jax.lax.scan(body, x, (ts, keys))
    return x


def ddim_sample(eps_fn: Callable, key: jax.Array, shape, k_steps: int, steps: int, clip: bool = True,
                eta: float = 0.0, x_init: jax.Array | None = None) -> jax.Array:
    s = cosine_schedule(k_steps)
    ac = jnp.asarray(s["alphas_cumprod"])
    ts = ddim_timesteps(k_steps, steps)
    ratio = k_steps // steps
    k0, key = jax.random.split(key)
    x = _start(k0, shape, x_init)
    keys = jax.random.split(key, steps)

    def body(x, inp):
        t, kk = inp
        eps = eps_fn(x, t)
        a_t = ac[t]
        prev = t - ratio
        a_prev = jnp.where(prev >= 0, ac[jnp.maximum(prev, 0)], 1.0)
        x0 = _x0(x, eps, a_t, clip)
        var = (1 - a_prev) / (1 - a_t) * (1 - a_t / a_prev)
        std = eta * jnp.sqrt(var)
        x = jnp.sqrt(a_prev) * x0 + jnp.sqrt(jnp.maximum(1 - a_prev - std ** 2, 0.0)) * eps
        if eta > 0:
            x = x + std * jax.random.normal(kk, shape, jnp.float32)
        return x, None

    x, _ = jax.lax.scan(body, x, (jnp.asarray(ts), keys))
    return x


def sample(eps_fn: Callable, key: jax.Array, shape, k_steps: int, method: str = "ddim", steps: int = 10,
           clip: bool = True, x_init: jax.Array | None = None) -> jax.Array:
    if method == "ddpm":
        return ddpm_sample(eps_fn, key, shape, k_steps, clip, x_init=x_init)
    if method == "ddim":
        return ddim_sample(eps_fn, key, shape, k_steps, steps, clip, x_init=x_init)
    raise ValueError(f"unknown sampler {method!r} (ddpm or ddim)")
