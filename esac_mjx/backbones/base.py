"""The interface every generative backbone implements, and running all heads' chains at once."""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from esac_mjx.config import ESACConfig
from esac_mjx.networks import PolicyNet, policy_forward

# f(x, time, s) -> prediction, already bound to one head's params.
PredictFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


class Trajectory(NamedTuple):
    """Network inputs and own prediction at the TIDE points; leading axis P (one per point)."""
    x: jax.Array     # (P, ..., d) input of the call
    time: jax.Array  # (P,) time value fed to the network
    pred: jax.Array  # (P, ..., d) the chain's own prediction there


class Generative(NamedTuple):
    """Pure functions of one generative backbone, with its schedule closed over."""
    sample: Callable[[PredictFn, jax.Array, jax.Array, tuple[int, ...]],
                     tuple[jax.Array, Trajectory]]
    noise: Callable[[jax.Array, jax.Array, jax.Array], jax.Array]   # (a0, time, eps) -> x
    target: Callable[[jax.Array, jax.Array], jax.Array]             # (a0, eps) -> regression target
    draw_time: Callable[[jax.Array, tuple[int, ...]], jax.Array]    # (key, shape) -> time
    invert: Callable[[jax.Array, jax.Array, jax.Array], jax.Array]  # (x_t, time, eps) -> a0


def tide_indices(cfg: ESACConfig) -> jax.Array:
    """Positions in the chain's call order (n = T-1 first) of the TIDE points n in
    cfg.tide_points."""
    T = cfg.denoise_steps
    return jnp.asarray([T - 1 - n for n in cfg.tide_points], dtype=jnp.int32)


def sample_heads(gen: Generative, net: PolicyNet, params: dict, s: jax.Array, key: jax.Array,
                 shape: tuple[int, ...]) -> tuple[jax.Array, Trajectory]:
    """Run every head's chain in one vmapped call. `params` has a leading head axis K; `s` is
    shared by all heads (shape[:-1] + (obs,)). Head k's chain draws from split(key, K)[k].
    Returns actions (K, *shape) and a Trajectory with leading axes (K, P, ...)."""
    K = jax.tree_util.tree_leaves(params)[0].shape[0]
    keys = jax.random.split(key, K)

    def one(p, k):
        return gen.sample(lambda x, t, ss: policy_forward(net, p, x, t, ss), s, k, shape)

    return jax.vmap(one)(params, keys)
