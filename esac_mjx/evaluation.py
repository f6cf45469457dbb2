"""The one evaluator: returns and lengths of parallel episodes under an acting function. The
trainer's after-epoch evaluation, `esac-eval` and the Brax-style evaluator all run it, so a saved
policy scores the same in each."""
from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from esac_mjx.envs import Env

Act = Callable[[jax.Array, jax.Array], jax.Array]  # (obs (n, obs), key) -> actions (n, d)


def episode_stats(act: Act, env: Env, episodes: int, episode_length: int,
                  key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Return and length of the first episode of each of `episodes` envs (jax.vmap over envs, a
    lax.scan over `episode_length` steps; reward and length stop counting once an episode is
    done, so an auto-reset env's second episode never counts). Traceable: jit or vmap it over
    seeds."""
    k_reset, k_run = jax.random.split(key)
    st = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))

    def step(carry, k):
        st, ret, steps, alive = carry
        st = jax.vmap(env.step)(st, act(st.obs, k))
        return (st, ret + alive * st.reward, steps + alive, alive * (1.0 - st.done)), None

    z = jnp.zeros(episodes)
    (_, ret, steps, _), _ = jax.lax.scan(step, (st, z, z, jnp.ones(episodes)),
                                         jax.random.split(k_run, episode_length))
    return ret, steps


def episode_returns(act: Act, env: Env, episodes: int, episode_length: int,
                    key: jax.Array) -> jax.Array:
    """The returns of `episode_stats`."""
    return episode_stats(act, env, episodes, episode_length, key)[0]
