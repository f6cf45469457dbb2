"""The one evaluator against a plain Python loop over each episode."""
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from esac_mjx.evaluation import episode_returns, episode_stats


class _State(NamedTuple):
    obs: jax.Array     # (2,): position, the step at which the episode ends
    reward: jax.Array
    done: jax.Array


class _Env:
    """An episode ends at a random step in [1, 7]; reward = obs[0] * action, obs[0] += action."""

    def reset(self, key):
        end = jax.random.randint(key, (), 1, 8).astype(jnp.float32)
        return _State(jnp.stack([jnp.float32(0.5), end]), jnp.float32(0), jnp.float32(0))

    def step(self, st, a):
        t = st.obs[1] - 1.0
        x = st.obs[0] + a[0]
        return _State(jnp.stack([x, t]), st.obs[0] * a[0], (t <= 0).astype(jnp.float32))


def _reference(env, act, episodes, length, key):
    # the loop's calls jitted: a few compiles, not one per eager op
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    row = jax.jit(lambda obs, k, i: act(jnp.tile(obs, (episodes, 1)), k)[i])
    k_reset, k_run = jax.random.split(key)
    starts = [reset(k) for k in jax.random.split(k_reset, episodes)]
    keys = jax.random.split(k_run, length)
    out, lengths = np.zeros(episodes, np.float64), np.zeros(episodes, np.float64)
    for i, st in enumerate(starts):
        for t in range(length):
            a = row(st.obs, keys[t], i)  # row i of the batched rule
            st = step(st, a)
            out[i] += float(st.reward)
            lengths[i] += 1
            if float(st.done):
                break
    return out, lengths


def test_episode_returns_match_a_python_loop_and_stop_at_done():
    env, episodes, length = _Env(), 6, 5
    act = lambda obs, k: jnp.tanh(obs[:, :1] + jax.random.normal(k, (obs.shape[0], 1)))
    key = jax.random.PRNGKey(3)
    got = np.asarray(jax.jit(lambda k: episode_returns(act, env, episodes, length, k))(key))
    want, want_lengths = _reference(env, act, episodes, length, key)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    ret, lengths = jax.jit(lambda k: episode_stats(act, env, episodes, length, k))(key)
    np.testing.assert_allclose(ret, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(lengths, want_lengths)
    # some episodes end before `length` (their later rewards must not count), some run to it
    reset = jax.jit(env.reset)
    ends = [float(reset(k).obs[1]) for k in jax.random.split(jax.random.split(key)[0], 6)]
    assert min(ends) < length <= max(ends), ends
    # vmappable over seeds, as the trainer runs it
    keys = jax.random.split(key, 2)
    batched = jax.jit(jax.vmap(lambda k: episode_returns(act, env, episodes, length, k)))(keys)
    np.testing.assert_allclose(batched[1], _reference(env, act, episodes, length, keys[1])[0],
                               rtol=1e-5, atol=1e-6)
