"""Running observation statistics, as Brax's `running_statistics` keeps them: a batched Welford
(Chan et al.'s parallel) update of the mean and the summed squared deviations, and the std read
as clip(sqrt(summed_variance / count + std_eps), std_min, std_max).

Pure functions over a flax.struct pytree, so the state can ride in a jitted scan's carry and be
checkpointed with the rest of the train state. Observations may be an array or a pytree of arrays
(e.g. Playground's dict observations); the statistics then have the same structure."""
from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

Nest = Any


@flax.struct.dataclass
class RunningStats:
    count: jax.Array            # int32 scalar: samples seen (Brax: a 64-bit pair; 2^31 suffices
    mean: Nest                  # for one seed's run here)
    summed_variance: Nest       # sum over samples of (x - mean_old) * (x - mean_new)
    std: Nest                   # clipped std of everything seen so far (1 before any sample)
    std_eps: float = flax.struct.field(pytree_node=False, default=0.0)


def init(like: Nest, std_eps: float = 0.0) -> RunningStats:
    """Statistics for samples shaped like `like` (arrays or ShapeDtypeStructs, no batch axis)."""
    zeros = lambda x: jnp.zeros(x.shape, jnp.float32)  # noqa: E731
    ones = lambda x: jnp.ones(x.shape, jnp.float32)  # noqa: E731
    tm = jax.tree_util.tree_map
    return RunningStats(count=jnp.zeros((), jnp.int32), mean=tm(zeros, like),
                        summed_variance=tm(zeros, like), std=tm(ones, like), std_eps=std_eps)


def update(state: RunningStats, batch: Nest, *, std_min_value: float = 1e-6,
           std_max_value: float = 1e6) -> RunningStats:
    """Fold a batch (leading batch axes, then each sample's shape) into the statistics. Updating
    with two halves of a batch gives the statistics of the whole batch (up to rounding)."""
    if jax.tree_util.tree_structure(batch) != jax.tree_util.tree_structure(state.mean):
        raise ValueError(f"batch structure {jax.tree_util.tree_structure(batch)} differs from the "
                         f"statistics' {jax.tree_util.tree_structure(state.mean)}")
    first, ref = jax.tree_util.tree_leaves(batch)[0], jax.tree_util.tree_leaves(state.mean)[0]
    batch_dims = first.shape[:first.ndim - ref.ndim]
    for x, m in zip(jax.tree_util.tree_leaves(batch), jax.tree_util.tree_leaves(state.mean)):
        if x.shape != batch_dims + m.shape:  # compatible shapes would broadcast silently
            raise ValueError(f"batch leaf of shape {x.shape} does not match batch axes "
                             f"{batch_dims} + sample shape {m.shape}")
    axes = tuple(range(len(batch_dims)))
    n = 1
    for d in batch_dims:
        n *= d
    count = state.count + n
    count_f = count.astype(jnp.float32)

    def node(mean, summed_variance, x):
        x = x.astype(jnp.float32)
        diff_old = x - mean
        mean = mean + jnp.sum(diff_old, axis=axes) / count_f
        summed_variance = summed_variance + jnp.sum(diff_old * (x - mean), axis=axes)
        return mean, summed_variance

    tm = jax.tree_util.tree_map
    pairs = tm(node, state.mean, state.summed_variance, batch)
    mean = tm(lambda _, p: p[0], state.mean, pairs)
    summed = tm(lambda _, p: p[1], state.mean, pairs)

    def std(s):
        s = jnp.maximum(s, 0.0)  # rounding can take it below 0
        return jnp.clip(jnp.sqrt(s / count_f + state.std_eps), std_min_value, std_max_value)

    return RunningStats(count=count, mean=mean, summed_variance=summed, std=tm(std, summed),
                        std_eps=state.std_eps)


def normalize(batch: Nest, state: RunningStats, max_abs_value: float | None = None) -> Nest:
    """(x - mean) / std leaf by leaf (inexact dtypes only, as Brax), optionally clipped."""
    def leaf(x, mean, std):
        if not jnp.issubdtype(x.dtype, jnp.inexact):
            return x
        y = (x - mean) / std
        return y if max_abs_value is None else jnp.clip(y, -max_abs_value, max_abs_value)
    return jax.tree_util.tree_map(leaf, batch, state.mean, state.std)


def denormalize(batch: Nest, state: RunningStats) -> Nest:
    """The inverse of `normalize` (without clipping)."""
    def leaf(x, mean, std):
        return x * std + mean if jnp.issubdtype(x.dtype, jnp.inexact) else x
    return jax.tree_util.tree_map(leaf, batch, state.mean, state.std)
