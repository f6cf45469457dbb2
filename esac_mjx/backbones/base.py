"""The interface every generative backbone implements, and running all heads' chains at once."""
from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from esac_mjx.config import ESACConfig
from esac_mjx.networks import PolicyNet, policy_forward, split_policy

# f(x, time, s) -> prediction, already bound to one head's params.
PredictFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


class ChainNet(NamedTuple):
    """A head's network as a T-step chain calls it: `table(times)` runs once per chain, before
    the loop, on the (T,) times in call order and gives per-step rows (a pytree with leading axis
    T, or None); `predict(x, time, row)` is one step's call with that step's time and row."""
    table: Callable[[jax.Array], Any]
    predict: Callable[[jax.Array, jax.Array, Any], jax.Array]


def plain_chain(f: PredictFn, s: jax.Array) -> ChainNet:
    """f(x, time, s) at every step, nothing precomputed."""
    return ChainNet(lambda times: None, lambda x, t, _: f(x, t, s))


def hoisted_chain(net: PolicyNet, params: dict, s: jax.Array) -> ChainNet:
    """One head's policy with its first layer split (networks.split_policy): W_s s once per
    chain at s's own shape (e.g. (E, 1, obs) for E states' N draws), W_e e(t) as a (T, hidden)
    table, so each step adds only W_x x and the rest of the MLP."""
    sp = split_policy(net, params)
    hs = sp.state(s)
    return ChainNet(sp.time, lambda x, t, row: sp.rest(x, hs, row))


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
    # (chain net, key, shape) -> as sample; sample(f, s, ...) is run(plain_chain(f, s), ...)
    run: Callable[[ChainNet, jax.Array, tuple[int, ...]], tuple[jax.Array, Trajectory]]
    # (net, one head's params, s, key, shape) -> as sample, the whole chain in one kernel
    # launch (net.chain); None where the backbone has no such kernel
    run_fused: Callable[..., tuple[jax.Array, Trajectory]] | None = None


def tide_indices(cfg: ESACConfig) -> jax.Array:
    """Positions in the chain's call order (n = T-1 first) of the TIDE points n in
    cfg.tide_points."""
    T = cfg.denoise_steps
    return jnp.asarray([T - 1 - n for n in cfg.tide_points], dtype=jnp.int32)


def sample_heads(gen: Generative, net: PolicyNet, params: dict, s: jax.Array, key: jax.Array,
                 shape: tuple[int, ...]) -> tuple[jax.Array, Trajectory]:
    """Run every head's chain in one vmapped call. `params` has a leading head axis K; `s` is
    shared by all heads and broadcasts to shape[:-1] + (obs,) (pass (E, 1, obs) for N draws at
    each of E states: the hoisted first layer (`net.hoist`) then computes W_s s on E rows).
    Head k's chain draws from split(key, K)[k]. Returns actions (K, *shape) and a Trajectory
    with leading axes (K, P, ...)."""
    K = jax.tree_util.tree_leaves(params)[0].shape[0]
    keys = jax.random.split(key, K)
    hoist = net.hoist and not net.fused
    s_full = s if hoist else jnp.broadcast_to(s, shape[:-1] + s.shape[-1:])

    def one(p, k):
        if getattr(net, "chain", False) and net.fused and gen.run_fused is not None:
            return gen.run_fused(net, p, s_full, k, shape)
        if hoist:
            return gen.run(hoisted_chain(net, p, s), k, shape)
        return gen.sample(lambda x, t, ss: policy_forward(net, p, x, t, ss), s_full, k, shape)

    return jax.vmap(one)(params, keys)
