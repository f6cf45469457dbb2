"""The critic ensemble's read-outs: every critic at once, head k's pessimistic pair, and the
best of a set of candidates by a pair's min Q."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from esac_mjx.config import ESACConfig
from esac_mjx.networks import CriticNet, critic_forward
from esac_mjx.types import Params


def circular_pairs(num_heads: int) -> jax.Array:
    """Row k = (k, (k + 1) % K): head k's pessimistic pair. K = 1 pairs SDAC's twin critics
    (0, 1)."""
    if num_heads < 1:
        raise ValueError(f"num_heads={num_heads} must be >= 1")
    if num_heads == 1:
        return jnp.asarray([[0, 1]], dtype=jnp.int32)
    k = np.arange(num_heads)
    return jnp.asarray(np.stack([k, (k + 1) % num_heads], axis=1), dtype=jnp.int32)


def critic_pairs(cfg: ESACConfig) -> jax.Array:
    """Pairs used for importance weights: circular, or (0, 1) for every head when
    critic_mode='shared'."""
    if cfg.critic_mode == "shared":
        return jnp.zeros((cfg.num_heads, 2), jnp.int32).at[:, 1].set(1)
    return circular_pairs(cfg.num_heads)


def take_heads(params: Params, idx: jax.Array) -> Params:
    return jax.tree_util.tree_map(lambda p: p[idx], params)


def apply_all(critic_net: CriticNet, critic_params: Params, s: jax.Array, a: jax.Array
              ) -> jax.Array:
    """Every critic on the same (s, a): (C, ...). Differentiable (the plain MLP)."""
    return jax.vmap(critic_net.apply, in_axes=(0, None, None))(critic_params, s, a)


def read_all(critic_net: CriticNet, critic_params: Params, s: jax.Array, a: jax.Array
             ) -> jax.Array:
    """apply_all for a read no gradient flows through: a fused critic runs its kernel, one
    launch for all C critics."""
    return jax.vmap(functools.partial(critic_forward, critic_net),
                    in_axes=(0, None, None))(critic_params, s, a)


def pair_min_q(critic_net: CriticNet, critic_params: Params, pairs: jax.Array, s: jax.Array,
               a: jax.Array) -> jax.Array:
    """q_k = min(Q_{pairs[k,0]}, Q_{pairs[k,1]})(s[k], a[k]); s, a carry a leading K axis
    -> (K, ...). Both columns of the pairs run in one vmapped call, so each layer is one batched
    matmul over the 2K gathered critics (the inputs shared by a pair's two critics, not
    copied). A read under no gradient: a fused critic runs its kernel."""
    both = jax.tree_util.tree_map(lambda p: p[pairs.T], critic_params)   # (2, K, ...)
    one = functools.partial(critic_forward, critic_net)
    q = jax.vmap(jax.vmap(one), in_axes=(0, None, None))(both, s, a)
    return jnp.minimum(q[0], q[1])


def all_q(critic_net: CriticNet, critic_params: Params, s: jax.Array, cands: jax.Array
          ) -> jax.Array:
    """Every critic on every candidate: s (E, obs), cands (K, E, N, d) -> (C, K, E, N)."""
    sb = jnp.broadcast_to(s[None, :, None], cands.shape[:-1] + s.shape[-1:])
    return read_all(critic_net, critic_params, sb, cands)


def own_pair_score(critic_net: CriticNet, critic_params: Params, pairs: jax.Array, s: jax.Array,
                   cands: jax.Array) -> jax.Array:
    """Each candidate scored by its own head's pair-min q_k: s (E, obs), cands (K, E, N, d)
    -> (K, E, N)."""
    sb = jnp.broadcast_to(s[None, :, None], cands.shape[:-1] + s.shape[-1:])
    return pair_min_q(critic_net, critic_params, pairs, sb, cands)


def best_of_n(critic_net: CriticNet, critic_params: Params, pair: jax.Array, s: jax.Array,
              cands: jax.Array) -> jax.Array:
    """Per state, the candidate with the highest min(Q_pair0, Q_pair1). s (B, obs),
    cands (B, N, d) -> (B, d)."""
    sb = jnp.broadcast_to(s[:, None, :], cands.shape[:-1] + s.shape[-1:])
    q = pair_min_q(critic_net, critic_params, pair[None], sb[None], cands[None])[0]
    return jnp.take_along_axis(cands, jnp.argmax(q, axis=-1)[:, None, None], axis=1)[:, 0]
