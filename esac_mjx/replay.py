"""Device replay ring for one seed: writes go to (ptr + i) % capacity, no whole-buffer copies."""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from esac_mjx.types import Batch


@flax.struct.dataclass
class Replay:
    obs: jax.Array        # (C, obs)
    action: jax.Array     # (C, d)
    reward: jax.Array     # (C,)
    next_obs: jax.Array   # (C, obs)
    terminal: jax.Array   # (C,) episode ended by the task: no bootstrap
    truncation: jax.Array  # (C,) time limit: bootstrap through it
    ptr: jax.Array        # int32 next write slot
    size: jax.Array       # int32 filled slots

    @property
    def capacity(self) -> int:
        return self.reward.shape[0]


def create(capacity: int, obs_dim: int, action_dim: int) -> Replay:
    z = lambda *s: jnp.zeros(s, jnp.float32)
    return Replay(z(capacity, obs_dim), z(capacity, action_dim), z(capacity), z(capacity, obs_dim),
                  z(capacity), z(capacity), jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def insert(r: Replay, obs: jax.Array, action: jax.Array, reward: jax.Array, next_obs: jax.Array,
           terminal: jax.Array, truncation: jax.Array, valid: jax.Array | bool = True) -> Replay:
    """Append E transitions (leading axis E) at the ring's write pointer. Where `valid` is
    False the rows are written but not counted (pointer and size stay): slots past `size`,
    never sampled, overwritten by the next insert."""
    cap = r.capacity
    n = reward.shape[0] * valid
    idx = (r.ptr + jnp.arange(reward.shape[0])) % cap
    return r.replace(
        obs=r.obs.at[idx].set(obs), action=r.action.at[idx].set(action),
        reward=r.reward.at[idx].set(reward), next_obs=r.next_obs.at[idx].set(next_obs),
        terminal=r.terminal.at[idx].set(terminal), truncation=r.truncation.at[idx].set(truncation),
        ptr=(r.ptr + n) % cap, size=jnp.minimum(r.size + n, cap))


def sample(r: Replay, key: jax.Array, batch_size: int) -> Batch:
    """Uniform over the filled slots."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(r.size, 1))
    return Batch(r.obs[idx], r.action[idx], r.reward[idx], r.next_obs[idx], r.terminal[idx])


def nbytes(capacity: int, obs_dim: int, action_dim: int) -> int:
    return 4 * capacity * (2 * obs_dim + action_dim + 3)
