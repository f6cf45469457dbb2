"""fused_critic: the critic reads taken under no gradient run the Mosaic MLP kernel. Its numbers
in Pallas' GPU interpreter against float64 critics, an update step's losses and gradients against
the plain path's, the training epoch's launches lowered for CUDA, and its refusals."""
from __future__ import annotations

import dataclasses
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy_reference import np_mlp

from esac_mjx import critics, kernels, presets
from esac_mjx import kernels_mosaic as km
from esac_mjx.agent import Agent, Batch, make_losses
from esac_mjx.networks import critic_forward

OBS, ACT = 5, 3
SIZES = dict(hidden=(64, 64), critic_hidden=(64, 64), denoise_steps=4, num_particles=4,
             num_mc=4, eval_candidates=4, batch_size=8, tide_window=8, precision="bf16")


@pytest.fixture
def one_warpgroup(monkeypatch):
    """The interpreter runs a program's warpgroups as threads that can stall each other on a
    2-core machine: one warpgroup a program, as the kernel's own tests run it."""
    monkeypatch.setattr(km, "pick_warpgroups", lambda *a: 1)


def _bf16(a) -> np.ndarray:
    # in numpy (ml_dtypes' bfloat16, round-to-nearest-even as XLA's): no compile per shape
    return np.asarray(a, np.float32).astype(jnp.bfloat16).astype(np.float64)


def _agent(fused: bool, **over):
    cfg = presets.get("quick", **{**SIZES, **over})
    # only the critic reads fused (validate() would ask for fused sampling chains too): the
    # policy's chains stay plain XLA, so every difference below is the critic kernel's
    return Agent(dataclasses.replace(cfg, fused_critic=fused, fused_kernel="mosaic"), OBS, ACT,
                 total_updates=100)


def _q64(params, c, s, a) -> np.ndarray:
    """Critic c in float64 with the kernel's roundings (bf16 operands, exact sums)."""
    ks, bs = kernels.mlp_layers(jax.tree.map(lambda p: np.asarray(p)[c], params)["params"]["MLP_0"])
    return np_mlp(np.concatenate([s, a], -1), ks, bs, operand=_bf16)[..., 0]


def test_fused_reads_match_float64_critics(one_warpgroup):
    """read_all (every critic), pair_min_q (each head's pair) and best_of_n on random inputs:
    the fused reads equal float64 critics to the bf16 rounding of a hidden activation."""
    plain, fused = _agent(False, num_heads=3), _agent(True, num_heads=3)
    params = jax.jit(plain.init)(jax.random.PRNGKey(0)).critic
    k = jax.random.split(jax.random.PRNGKey(1), 2)
    s = np.asarray(jax.random.normal(k[0], (3, 7, 4, OBS)))
    a = np.asarray(jax.random.uniform(k[1], (3, 7, 4, ACT), minval=-1, maxval=1))
    want = np.stack([_q64(params, c, s[0], a[0]) for c in range(3)])
    # jitted reads: one compile each instead of dozens of eager ops
    read = lambda ag: jax.jit(functools.partial(critics.read_all, ag.critic_net))  # noqa: E731
    got = np.asarray(read(fused)(params, s[0], a[0]))
    xla = np.asarray(read(plain)(params, s[0], a[0]))
    scale = np.abs(want).max()
    assert got.shape == want.shape == (3, 7, 4)
    assert np.abs(got - want).max() < 2e-2 * scale and np.abs(xla - want).max() < 2e-2 * scale
    pairs = critics.circular_pairs(3)
    got = np.asarray(jax.jit(functools.partial(critics.pair_min_q, fused.critic_net))(
        params, pairs, s, a))
    want = np.stack([np.minimum(_q64(params, int(i), s[h], a[h]), _q64(params, int(j), s[h], a[h]))
                     for h, (i, j) in enumerate(np.asarray(pairs))])
    assert np.abs(got - want).max() < 2e-2 * scale
    assert np.mean(np.abs(got - want) < 1e-5 * (1 + np.abs(want))) > 0.8
    best = jax.jit(functools.partial(critics.best_of_n, fused.critic_net))(
        params, jnp.asarray([0, 1]), s[0, :, 0], a[0])
    sb = np.broadcast_to(s[0, :, :1], s[0].shape)  # one state per row of candidates
    pick = np.argmax(np.minimum(_q64(params, 0, sb, a[0]), _q64(params, 1, sb, a[0])), -1)
    np.testing.assert_array_equal(np.asarray(best), a[0][np.arange(7), pick])


def _batch(key, n=8) -> Batch:
    k = jax.random.split(key, 4)
    return Batch(jax.random.normal(k[0], (n, OBS)),
                 jax.random.uniform(k[1], (n, ACT), minval=-1, maxval=1),
                 jax.random.normal(k[2], (n,)), jax.random.normal(k[3], (n, OBS)),
                 (jnp.arange(n) % 3 == 0).astype(jnp.float32))


@pytest.mark.parametrize("candidates", ["policy", "reverse"])
def test_losses_with_fused_reads_follow_the_plain_path(one_warpgroup, candidates):
    """The critic loss (the TD target's best-of-N a' and Q' fused, the loss's own Q
    differentiated) and the policy loss (the candidates' weights fused) against the plain path:
    the same losses and gradients to the kernel's bf16 roundings."""
    plain, fused = (_agent(f, num_heads=2, policy_candidates=candidates) for f in (False, True))
    st = jax.jit(plain.init)(jax.random.PRNGKey(0))
    b, key = _batch(jax.random.PRNGKey(3)), jax.random.PRNGKey(4)
    for which, params in ((0, st.critic), (1, st.policy)):
        (lp, gp), (lf, gf) = (
            jax.jit(jax.value_and_grad(make_losses(ag.cfg, ag.actor, ag.critic_net,
                                                   ag.target_entropy)[which], has_aux=True))(
                params, st, b, key) for ag in (plain, fused))
        np.testing.assert_allclose(float(lf[0]), float(lp[0]), rtol=2e-2)
        gp, gf = (np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)]) for g in (gp, gf))
        assert np.linalg.norm(gf - gp) <= 0.05 * np.linalg.norm(gp), which
        assert np.linalg.norm(gp) > 0


def _launches(text: str) -> list[int]:
    """Each Mosaic launch's leading operand dimension (the MLPs it runs)."""
    return [int(m) for m in re.findall(r"custom_call @mosaic_gpu\w*\(.*? : \(tensor<(\d+)x", text)]


def test_training_epoch_runs_each_no_gradient_critic_read_as_one_launch(monkeypatch):
    """The fused-sampling epoch lowered for CUDA, K = 2 heads (C = 2 critics, 2K = 4 in a pair
    read): fused_critic adds one launch per no-gradient critic read and changes no other. The
    reads: TIDE's scores of every candidate (C), the TD target's best-of-N a' (head 0's pair:
    2) and Q' (C), the policy loss's candidate weights (2K)."""
    from conftest import abstract_state

    from esac_mjx import envs
    from esac_mjx.train import make_train
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    blocks = {}
    for fused in (False, True):
        cfg = presets.get("quick", **{**SIZES, "num_heads": 2}, fused_sampling=True,
                          fused_kernel="mosaic", fused_critic=fused)
        tr = make_train(cfg, envs.make_env("point_mass_jax"), num_envs=2, episode_length=10,
                        num_timesteps=200, num_eval_envs=2)
        blocks[fused] = _launches(kernels.lower_for_cuda(tr._epoch, abstract_state(tr, 1),
                                                         2).as_text())
    extra = list(blocks[True])
    for b in blocks[False]:
        extra.remove(b)
    assert sorted(extra) == [2, 2, 2, 4], (blocks[False], blocks[True])


def test_refusals_name_the_value():
    with pytest.raises(ValueError, match=r"fused_critic=True needs fused_sampling=True.*"
                                         r"fused_sampling=False"):
        presets.get("quick", fused_critic=True)
    with pytest.raises(ValueError, match=r"critic_hidden=\(96, 96\)"):
        presets.get("quick", **{**SIZES, "critic_hidden": (96, 96)}, fused_sampling=True,
                    fused_kernel="mosaic", fused_critic=True)
    with pytest.raises(ValueError, match=r"fused_kernel='triton'"):
        presets.get("quick", **SIZES, fused_sampling=True, fused_critic=True)


def test_unfused_critic_forward_is_apply():
    ag = _agent(False)
    params = jax.tree.map(lambda p: p[0], jax.jit(ag.init)(jax.random.PRNGKey(0)).critic)
    s, a = jnp.ones((4, OBS)), jnp.zeros((4, ACT))
    np.testing.assert_array_equal(np.asarray(critic_forward(ag.critic_net, params, s, a)),
                                  np.asarray(ag.critic_net.apply(params, s, a)))
