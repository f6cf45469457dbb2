"""Tanh-squashed Gaussian of the SAC baseline: reparameterised sample and its log-density."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def sample(mean: jax.Array, log_std: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """a = tanh(mean + std * z) and log pi(a | s) with the tanh change of variables."""
    z = jax.random.normal(key, mean.shape)
    u = mean + jnp.exp(log_std) * z
    logp = -0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)
    # log(1 - tanh(u)^2) written stably as 2 (log 2 - u - softplus(-2u)).
    logp = logp - 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(logp, axis=-1)


def mode(mean: jax.Array) -> jax.Array:
    return jnp.tanh(mean)
