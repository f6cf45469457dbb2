"""Running observation statistics against a float64 numpy reference and against Brax's own."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from esac_mjx import normalization as nz


def _reference(samples: np.ndarray, eps: float, lo: float = 1e-6, hi: float = 1e6):
    x = samples.astype(np.float64)
    return x.mean(0), np.clip(np.sqrt(x.var(0) + eps), lo, hi)


def test_matches_float64_reference_over_random_batches():
    rng = np.random.default_rng(0)
    # Offset and spread differ per coordinate; one coordinate is constant (std clips to std_min).
    scale = np.array([0.1, 1.0, 30.0, 0.0])
    batches = [rng.normal(5.0, 1.0, (b, 4)) * scale + np.array([-3.0, 0.0, 100.0, 2.0])
               for b in (7, 1, 64, 13)]
    st = nz.init(jnp.zeros(4), std_eps=1e-4)
    update = jax.jit(nz.update)
    for b in batches:
        st = update(st, jnp.asarray(b, jnp.float32))
    seen = np.concatenate(batches)
    mean, std = _reference(seen, 1e-4)
    assert int(st.count) == len(seen)
    np.testing.assert_allclose(np.asarray(st.mean), mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(st.std), std, rtol=1e-4)
    x = rng.normal(size=(5, 4))
    np.testing.assert_allclose(np.asarray(nz.normalize(jnp.asarray(x, jnp.float32), st)),
                               (x - mean) / std, rtol=1e-4, atol=1e-4)
    clipped = np.asarray(nz.normalize(jnp.asarray(x * 1e3, jnp.float32), st, max_abs_value=5.0))
    assert np.abs(clipped).max() <= 5.0
    back = nz.denormalize(nz.normalize(jnp.asarray(x, jnp.float32), st), st)
    np.testing.assert_allclose(np.asarray(back), x, rtol=1e-4, atol=1e-4)


def test_two_half_batches_equal_one_full_batch_and_nests_and_leading_axes():
    rng = np.random.default_rng(1)
    full = {"state": rng.normal(2.0, 3.0, (6, 8, 3)).astype(np.float32),   # (seeds?, envs, obs)
            "pixels": rng.uniform(0, 255, (6, 8, 2, 2)).astype(np.float32)}
    like = {"state": jnp.zeros(3), "pixels": jnp.zeros((2, 2))}
    st0 = nz.update(nz.init(like), {"state": jnp.ones((2, 3)), "pixels": jnp.ones((2, 2, 2))})
    one = nz.update(st0, full)
    halves = nz.update(nz.update(st0, jax.tree_util.tree_map(lambda x: x[:3], full)),
                       jax.tree_util.tree_map(lambda x: x[3:], full))
    assert int(one.count) == int(halves.count) == 2 + 48
    for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(halves)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-4)
    for k, d in (("state", (3,)), ("pixels", (2, 2))):
        seen = np.concatenate([np.ones((2,) + d), full[k].reshape((-1,) + d)])
        mean, std = _reference(seen, 0.0)
        np.testing.assert_allclose(np.asarray(one.mean[k]), mean, rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(np.asarray(one.std[k]), std, rtol=1e-4)
    with pytest.raises(ValueError, match=r"batch leaf of shape \(4, 5\) does not match"):
        nz.update(nz.init(jnp.zeros(3)), jnp.zeros((4, 5)))


def test_same_numbers_as_brax_running_statistics():
    from brax.training.acme import running_statistics as rs
    from brax.training.acme import specs

    rng = np.random.default_rng(2)
    ours = nz.init(jnp.zeros(5), std_eps=1e-2)
    theirs = rs.init_state(specs.Array((5,), jnp.dtype("float32")), std_eps=1e-2)
    for b in (3, 17, 1):
        x = jnp.asarray(rng.normal(-1.0, 4.0, (b, 5)), jnp.float32)
        ours, theirs = nz.update(ours, x), rs.update(theirs, x)
    for name in ("mean", "summed_variance", "std"):
        np.testing.assert_allclose(np.asarray(getattr(ours, name)),
                                   np.asarray(getattr(theirs, name)), rtol=1e-6, atol=1e-6)
