"""Ensemble diagnostics against float64 numpy references, their identical-heads limits, and the
probe entry point on every backbone (finite, vmap over seeds == per-seed calls)."""
from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from esac_mjx import diagnostics as dg
from esac_mjx import presets
from esac_mjx.agent import Agent

OBS, ACT, B = 5, 3, 6
TINY = dict(hidden=(16, 16), critic_hidden=(16, 16))
GEN = dict(TINY, denoise_steps=4, num_particles=4, num_mc=4, eval_candidates=4, num_heads=3)
CONFIGS = {
    "flow": ("quick", GEN),
    "diffusion": ("quick", dict(GEN, backbone="diffusion")),
    "sdac": ("quick", dict(GEN, backbone="diffusion", num_heads=1, exploration="best_of_n")),
    "sac": ("quick_sac", TINY),
}


def rand(shape, seed):
    return np.random.default_rng(seed).normal(size=shape) + 0.3  # non-zero mean: cosines not ~0


def ref_pairs(n):
    return list(itertools.combinations(range(n), 2))


# ---------------------------------------------------------------- numpy float64 references
def ref_head_cosine(a, state_mean=False):
    K = a.shape[0]
    v = [a[k].mean(0) if state_mean else a[k].ravel() for k in range(K)]
    cos = [[float(v[k] @ v[j] / (np.linalg.norm(v[k]) * np.linalg.norm(v[j]))) for j in range(K)]
           for k in range(K)]
    return np.mean([cos[k][j] for k in range(K) for j in range(K) if k != j])


def ref_function_distance(o):
    K, Bn, _ = o.shape
    num = np.mean([np.mean([np.sqrt(np.sum((o[k, b] - o[j, b]) ** 2)) for b in range(Bn)])
                   for k, j in ref_pairs(K)])
    den = np.mean([np.sqrt(np.sum(o[k, b] ** 2)) for k in range(K) for b in range(Bn)])
    return num / den


def ref_param_distance(tree):
    leaves = jax.tree_util.tree_leaves(tree)
    K = leaves[0].shape[0]
    theta = [np.concatenate([np.asarray(x[k], np.float64).ravel() for x in leaves])
             for k in range(K)]
    num = np.mean([np.linalg.norm(theta[k] - theta[j]) for k, j in ref_pairs(K)])
    return num / np.mean([np.linalg.norm(t) for t in theta])


def ref_action_std_per_dim(a):
    K, Bn, d = a.shape
    out = np.zeros(d)
    for i in range(d):
        for b in range(Bn):
            m = sum(a[k, b, i] for k in range(K)) / K
            out[i] += np.sqrt(sum((a[k, b, i] - m) ** 2 for k in range(K)) / K) / Bn
    return out


def ref_critic_distance(q):
    return np.mean([np.linalg.norm(q[i] - q[j]) / np.sqrt(q.shape[1])
                    for i, j in ref_pairs(q.shape[0])])


def test_metrics_match_numpy_reference():
    a = rand((4, B, ACT), 0)
    f32 = lambda x: np.asarray(x, np.float32)
    # each metric jitted: one compile instead of a dozen eager ops
    jit = lambda f, **kw: jax.jit(functools.partial(f, **kw))
    np.testing.assert_allclose(jit(dg.head_cosine)(f32(a)), ref_head_cosine(a), rtol=1e-5)
    np.testing.assert_allclose(jit(dg.head_cosine, state_mean=True)(f32(a)),
                               ref_head_cosine(a, True), rtol=1e-5)
    np.testing.assert_allclose(jit(dg.function_distance)(f32(a)), ref_function_distance(a),
                               rtol=1e-5)
    np.testing.assert_allclose(jit(dg.action_std_per_dim)(f32(a)), ref_action_std_per_dim(a),
                               rtol=1e-5)
    np.testing.assert_allclose(jit(dg.action_std)(f32(a)), ref_action_std_per_dim(a).mean(),
                               rtol=1e-5)
    tree = {"w": f32(rand((4, 3, 2), 1)), "b": [f32(rand((4, 2), 2)), f32(rand((4,), 3))]}
    np.testing.assert_allclose(jit(dg.param_distance)(tree), ref_param_distance(tree), rtol=1e-5)
    q = rand((5, 7), 4)
    np.testing.assert_allclose(jit(dg.critic_distance)(f32(q)), ref_critic_distance(q), rtol=1e-5)


def test_identical_and_single_heads():
    one = jnp.asarray(rand((1, B, ACT), 5), jnp.float32)
    same = jnp.repeat(one, 4, axis=0)
    np.testing.assert_allclose(dg.head_cosine(same), 1.0, rtol=1e-6)
    assert float(dg.function_distance(same)) == 0.0
    assert float(dg.action_std(same)) == 0.0
    tree = {"w": jnp.repeat(jnp.ones((1, 3, 2)), 4, 0),
            "b": jnp.repeat(jnp.full((1, 2), -2.0), 4, 0)}
    assert float(dg.param_distance(tree)) == 0.0
    assert float(dg.critic_distance(jnp.repeat(one[:, :, 0], 3, axis=0))) == 0.0
    # K = 1: defined values, not NaN from an empty mean over pairs
    assert float(dg.head_cosine(one)) == 1.0
    assert float(dg.function_distance(one)) == 0.0
    assert float(dg.param_distance({"w": one})) == 0.0
    assert float(dg.action_std(one)) == 0.0
    # zero outputs / zero vectors: guarded, finite
    z = jnp.zeros((3, B, ACT))
    assert float(dg.function_distance(z)) == 0.0 and float(dg.head_cosine(z)) == 0.0


@functools.cache
def _setup(name, seeds=2):
    preset, over = CONFIGS[name]
    cfg = presets.get(preset, **over)
    ag = Agent(cfg, OBS, ACT, total_updates=10)
    if name == "sdac":
        # Same nets as "diffusion": its first head and first 2 critics are a valid K = 1 state for
        # everything the diagnostics read, and skip a second init compile (seconds on 2 cores).
        st = _setup("diffusion", seeds)[2]
        h = lambda tree, n: jax.tree_util.tree_map(lambda x: x[:, :n], tree)
        st = st.replace(policy=h(st.policy, 1), policy_target=h(st.policy_target, 1),
                        critic=h(st.critic, 2), critic_target=h(st.critic_target, 2))
    else:
        # Per-seed inits, stacked, in one jitted lax.map: one compile instead of ~100 eager ops
        # (vmap(init), jitted or not, costs several more seconds of tracing/compiling)
        st = jax.jit(lambda k: jax.lax.map(ag.init, k))(
            jnp.stack([jax.random.PRNGKey(i) for i in range(seeds)]))
    k = jax.random.split(jax.random.PRNGKey(1), 3)
    obs = jax.random.normal(k[0], (seeds, B, OBS))
    act = jax.random.uniform(k[1], (seeds, B, ACT), minval=-1.0, maxval=1.0)
    keys = jax.random.split(k[2], seeds)
    return cfg, ag, st, obs, act, keys


@functools.cache
def _probe_fn(name):
    """One jitted per-seed probe_diagnostics per config, shared by the tests (compiles dominate)."""
    ag = _setup(name)[1]
    return jax.jit(lambda s, o, a, k, i: dg.probe_diagnostics(ag, s, o, a, k,
                                                              init_critic_distance=i))


@pytest.mark.parametrize("name", list(CONFIGS))
def test_probe_diagnostics_finite_and_vmap_equals_per_seed(name):
    cfg, ag, st, obs, act, keys = _setup(name)
    init = jnp.asarray([0.5, 2.0])
    fn = _probe_fn(name)
    batched = jax.jit(jax.vmap(fn))(st, obs, act, keys, init)
    has_delta = not ag.gaussian and cfg.num_heads >= 2
    want = {"diag_critic_distance", "diag_critic_distance_ratio", "diag_head_cosine",
            "diag_head_cosine_state_mean", "diag_action_std", "diag_function_distance",
            "diag_param_distance"}
    if has_delta:
        want |= {"diag_delta_traj", "diag_delta_0", "diag_delta_ratio"}
    assert set(batched) == want
    batched = jax.tree_util.tree_map(np.asarray, batched)
    seed = jax.jit(lambda t, i: jax.tree_util.tree_map(lambda x: x[i], t))  # one compile, not ~50
    for i in range(2):
        one = jax.tree_util.tree_map(np.asarray, fn(*seed((st, obs, act, keys, init), i)))
        for k, v in one.items():
            assert v.shape == () and np.isfinite(float(v)), (k, v)
            np.testing.assert_allclose(batched[k][i], v, rtol=1e-5, atol=1e-7, err_msg=k)
        np.testing.assert_allclose(one["diag_critic_distance_ratio"],
                                   one["diag_critic_distance"] / np.asarray(init)[i], rtol=1e-6)
        assert one["diag_critic_distance"] > 0  # independently initialised critics differ
    if cfg.num_heads >= 2:  # independently initialised heads differ in every sense
        assert float(one["diag_function_distance"]) > 0 and float(one["diag_param_distance"]) > 0
        assert float(one["diag_head_cosine"]) < 1 and float(one["diag_action_std"]) > 0
        assert float(one["diag_head_cosine_state_mean"]) < 1
        assert float(one["diag_delta_traj"]) > 0 and float(one["diag_delta_0"]) > 0
    else:  # K = 1: head metrics at their single-head values
        assert float(one["diag_head_cosine"]) == 1.0 and float(one["diag_function_distance"]) == 0.0
        assert float(one["diag_head_cosine_state_mean"]) == 1.0
        assert float(one["diag_param_distance"]) == 0.0 and float(one["diag_action_std"]) == 0.0


@pytest.mark.parametrize("name", ["flow", "diffusion"])
def test_probe_diagnostics_identical_heads(name):
    cfg, ag, st, obs, act, keys = _setup(name)
    st = jax.tree_util.tree_map(lambda x: x[0], st)
    copy0 = lambda tree: jax.tree_util.tree_map(lambda p: jnp.broadcast_to(p[:1], p.shape), tree)
    st = st.replace(policy=copy0(st.policy), policy_target=copy0(st.policy_target))
    out = _probe_fn(name)(st, obs[0], act[0], keys[0], jnp.ones((), jnp.float32))
    assert float(out["diag_param_distance"]) == 0.0
    np.testing.assert_allclose(out["diag_function_distance"], 0.0, atol=1e-6)
    np.testing.assert_allclose(out["diag_delta_traj"], 0.0, atol=1e-6)
    # chains share their noise across heads, so identical heads give identical actions
    np.testing.assert_allclose(out["diag_head_cosine"], 1.0, rtol=1e-5)
    np.testing.assert_allclose(out["diag_head_cosine_state_mean"], 1.0, rtol=1e-5)
    np.testing.assert_allclose(out["diag_action_std"], 0.0, atol=1e-6)
