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
    lax.cond. fn is traced once, to a jaxpr that gives the skip branch its output structure and
    that the taken branch replays: tracing it again for lax.cond would double the cost of every
    nested cond_or_zeros at each level (the learning step holds three)."""
    closed, shape = jax.make_jaxpr(fn, return_shape=True)(carry)
    out_tree = jax.tree_util.tree_structure(shape)
    zeros = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shape[1])

    def taken(c):
        flat = jax.core.eval_jaxpr(closed.jaxpr, closed.consts, *jax.tree_util.tree_leaves(c))
        return jax.tree_util.tree_unflatten(out_tree, flat)

    return jax.lax.cond(pred, taken, lambda c: (c, zeros), carry)
