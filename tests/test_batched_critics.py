"""critics.pair_min_q: every pair's two critics in one vmapped call (one batched matmul a layer),
against the float64 numpy critics on random inputs."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from numpy_reference import critic_setup, np_critic, rng

from esac_mjx.critics import circular_pairs, pair_min_q


def _dots(jaxpr) -> int:
    n = 0
    for e in jaxpr.eqns:
        n += e.primitive.name == "dot_general"
        for v in e.params.values():
            inner = getattr(v, "jaxpr", None)
            if inner is not None:
                n += _dots(getattr(inner, "jaxpr", inner))
    return n


def test_pair_min_q_is_one_batched_matmul_a_layer_and_exact():
    K, obs, d, hidden = 3, 4, 2, (16, 16)
    net, params = critic_setup(K, obs, d, hidden, seed=4)
    r = rng(41)
    s, a = r.normal(size=(K, 5, 6, obs)), r.uniform(-1, 1, size=(K, 5, 6, d))
    pairs = circular_pairs(K)
    f = lambda p, s, a: pair_min_q(net, p, pairs, s, a)
    args = (params, jnp.asarray(s, jnp.float32), jnp.asarray(a, jnp.float32))
    got = np.asarray(jax.jit(f)(*args))
    pr = np.asarray(pairs)
    want = np.stack([np.minimum(np_critic(params, pr[k, 0], s[k], a[k]),
                                np_critic(params, pr[k, 1], s[k], a[k])) for k in range(K)])
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert _dots(jax.make_jaxpr(f)(*args).jaxpr) == len(hidden) + 1  # not 2 per layer
