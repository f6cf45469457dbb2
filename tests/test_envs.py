"""The embedded tasks: the plain-JAX point mass follows the MJX one it stands in for in tests."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from esac_mjx import envs


def test_point_mass_jax_follows_the_mjx_point_mass():
    mjx_env, jax_env = envs.make_env("point_mass"), envs.make_env("point_mass_jax")
    assert envs.env_dims(mjx_env) == envs.env_dims(jax_env) == (4, 2)
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    # Actions beyond the control range too: both must clip them the same way.
    actions = jax.random.uniform(jax.random.PRNGKey(8), (40, 3, 2), minval=-1.5, maxval=1.5)

    def rollout(env):
        def step(st, a):
            st = jax.vmap(env.step)(st, a)
            return st, (st.obs, st.reward)
        first = jax.vmap(env.reset)(keys)
        return first.obs, jax.lax.scan(step, first, actions)[1]

    obs0_m, (obs_m, rew_m) = jax.jit(lambda: rollout(mjx_env))()
    obs0_j, (obs_j, rew_j) = jax.jit(lambda: rollout(jax_env))()
    np.testing.assert_array_equal(obs0_m, obs0_j)
    np.testing.assert_allclose(obs_j, obs_m, atol=2e-5)
    np.testing.assert_allclose(rew_j, rew_m, atol=2e-5)
    # The states move: a constant trajectory would pass the comparison above trivially.
    assert float(jnp.abs(obs_m[-1] - obs0_m).min()) > 1e-3
