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
    nested cond_or_zeros at each level (the learning step holds three). A Python bool `pred`
    (known when tracing) builds no conditional: fn itself, or the zeros."""
    if isinstance(pred, bool):
        if pred:
            return fn(carry)
        shape = jax.eval_shape(fn, carry)[1]
        return carry, jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shape)
    closed, shape = jax.make_jaxpr(fn, return_shape=True)(carry)
    out_tree = jax.tree_util.tree_structure(shape)
    zeros = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), shape[1])

    def taken(c):
        flat = jax.core.eval_jaxpr(closed.jaxpr, closed.consts, *jax.tree_util.tree_leaves(c))
        return jax.tree_util.tree_unflatten(out_tree, flat)

    return jax.lax.cond(pred, taken, lambda c: (c, zeros), carry)


def epoch_means(per_iter: dict[str, Mean], length: int, num_seeds: int) -> dict[str, jax.Array]:
    """An epoch's per-seed means over its `length` iterations (a quantity with no sample this
    epoch, losses in warm-up, reads 0), its finished training episodes, and the NaN guard: each
    seed's first iteration whose logged quantities went non-finite (`length` where none did)."""
    bad = sum(~jnp.isfinite(m.total).reshape(length, num_seeds, -1).all(2)
              for m in per_iter.values())
    acc = jax.tree_util.tree_map(lambda x: x.sum(0), per_iter)
    out = {k: m.total / jnp.maximum(m.count, 1.0) for k, m in acc.items()}
    out["train_episodes"] = acc["train_episode_return"].count
    out["first_nonfinite_iter"] = jnp.where(bad > 0, jnp.arange(length)[:, None], length).min(0)
    return out


def finite_per_seed(tree: Any) -> jax.Array:
    """Whether every number of each seed's slice of `tree` (leading seed axis) is finite."""
    return jnp.stack([jnp.isfinite(x).reshape(x.shape[0], -1).all(1)
                      for x in jax.tree_util.tree_leaves(tree)]).all(0)
