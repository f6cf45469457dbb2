"""Logged quantities inside the compiled epoch: each a (weighted sum, total weight) pytree that
functions return, rather than a dict they mutate while tracing."""
from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class Mean(NamedTuple):
    """A logged quantity as (weighted sum, total weight): sums add up over updates, iterations
    and the epoch, and the epoch's mean is total / count."""
    total: jax.Array
    count: jax.Array


def weighted(values: dict[str, jax.Array], weight: Any) -> dict[str, Mean]:
    w = jnp.asarray(weight, jnp.float32)
    return {k: Mean(v * w, w) for k, v in values.items()}


def merge(*parts: dict[str, Mean]) -> dict[str, Mean]:
    out: dict[str, Mean] = {}
    for p in parts:
        assert not out.keys() & p.keys(), f"metric logged twice: {out.keys() & p.keys()}"
        out.update(p)
    return out


def cond_or_zeros(pred: jax.Array, fn: Callable[[Any], tuple[Any, Any]], carry: Any
                  ) -> tuple[Any, Any]:
    """fn(carry) -> (carry, out) where pred holds, else (carry, zeros shaped like out), as one
    lax.cond (jax.eval_shape gives the skip branch fn's output structure)."""
    _, shape = jax.eval_shape(fn, carry)
    zeros = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shape)
    return jax.lax.cond(pred, fn, lambda c: (c, zeros), carry)
