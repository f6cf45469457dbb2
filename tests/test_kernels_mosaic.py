"""The Hopper kernel (kernels_mosaic.mosaic_mlp): its numbers in Pallas' GPU interpreter against a
float64 MLP that rounds the same operands to bf16, its vmap folding, its lowering for CUDA (one
launch per chain step; a training epoch's four: test_kernels) and its refusals."""
from __future__ import annotations

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy_reference import np_mish, np_mlp

from esac_mjx import kernels, presets
from esac_mjx import kernels_mosaic as km

DIMS = (51, 128, 128, 128, 8)  # Ant's policy input (27 + 8 + 16) at half the hidden width


def _bf16(a) -> np.ndarray:
    # in numpy (ml_dtypes' bfloat16, round-to-nearest-even as XLA's): no compile per shape
    return np.asarray(a, np.float32).astype(jnp.bfloat16).astype(np.float64)


def _reference(x, ks, bs) -> np.ndarray:
    """float64 MLP with the kernel's roundings: bf16 operands (inputs, weights, the hidden
    activations each layer reads), exact sums and biases."""
    return np_mlp(x, ks, bs, operand=_bf16)


@functools.partial(jax.jit, static_argnames="dims")  # one compile, not dozens of eager ops
def _params(key, dims=DIMS):
    ks = [jax.random.normal(jax.random.fold_in(key, i), (a, b)) / np.sqrt(a)
          for i, (a, b) in enumerate(zip(dims[:-1], dims[1:]))]
    bs = [0.1 * jax.random.normal(jax.random.fold_in(key, 10 + i), (b,))
          for i, b in enumerate(dims[1:])]
    return ks, bs


def _close(got, want) -> None:
    """Equal to float32 rounding, except where a hidden activation fell on the other side of a
    bf16 rounding boundary (f32 against float64 sums): then one bf16 step moves the outputs."""
    err = np.abs(np.asarray(got, np.float64) - want)
    assert got.shape == want.shape and err.max() < 2e-2, err.max()
    assert np.mean(err < 1e-5 * (1 + np.abs(want))) > 0.9, np.mean(err < 1e-5)


def test_interpreted_kernel_matches_float64_and_folds_vmap_into_one_launch():
    """One warpgroup per program (the interpreter runs a program's warpgroups as threads that
    can stall each other on a 2-core machine); 2 slots for 5 weight tiles, so the ring refills;
    200 rows: padding to whole programs."""
    key = jax.random.PRNGKey(0)
    run = lambda x, k, b: km.mosaic_mlp(x, k, b, slots=2, warpgroups=1)  # noqa: E731
    ks, bs = _params(key)
    x = jax.random.normal(jax.random.fold_in(key, 99), (200, DIMS[0]))
    want = _reference(x, ks, bs)
    _close(run(x, ks, bs), want)
    _close(km.mosaic_mlp(x, ks, bs, slots=3, warpgroups=1), want)
    _close(km.mosaic_mlp(x, ks, bs, slots=2, warpgroups=1, narrow_out=True), want)  # 8 columns
    # seeds x heads, each with its own weights and rows: vmap of vmap, one grid of 6 MLPs
    sets = [[_params(jax.random.fold_in(key, 100 + 3 * s + h)) for h in range(3)] for s in range(2)]
    stack = lambda i, j: np.asarray([[sets[s][h][i][j] for h in range(3)]  # noqa: E731
                                     for s in range(2)])
    kst = [stack(0, j) for j in range(4)]
    bst = [stack(1, j) for j in range(4)]
    xs = jax.random.normal(jax.random.fold_in(key, 7), (2, 3, 40, DIMS[0]))
    out = jax.jit(jax.vmap(jax.vmap(run)))(xs, kst, bst)
    xn = np.asarray(xs)
    want = np.stack([np.stack([_reference(xn[s, h], *sets[s][h]) for h in range(3)])
                     for s in range(2)])
    _close(out, want)
    # only the rows mapped: one MLP, more rows
    out = jax.jit(jax.vmap(run, in_axes=(0, None, None)))(xn[0], ks, bs)
    _close(out, np.stack([_reference(xn[0, h], ks, bs) for h in range(3)]))


def test_rsqrt_mish_matches_float64_and_the_approx_kernel_the_reference():
    """`mish_rsqrt` (the approx_math kernel's activation) is Mish: against float64 on random
    inputs across its range, and in the interpreted kernel against the same float64 MLP."""
    x = np.concatenate([np.linspace(-30.0, 30.0, 2001),
                        np.random.default_rng(0).normal(0.0, 4.0, 5000)]).astype(np.float32)
    got, want = np.asarray(km.mish_rsqrt(jnp.asarray(x)), np.float64), np_mish(np.float64(x))
    assert np.max(np.abs(got - want) / (1e-6 + np.abs(want))) < 1e-5
    key = jax.random.PRNGKey(3)
    ks, bs = _params(key)
    x = jax.random.normal(jax.random.fold_in(key, 9), (70, DIMS[0]))
    _close(km.mosaic_mlp(x, ks, bs, slots=2, warpgroups=1, approx_math=True),
           _reference(x, ks, bs))


def _cuda_text(f, *args) -> str:
    return kernels.lower_for_cuda(jax.jit(f), *args).as_text()


def _launches(text: str) -> int:
    return len(re.findall(r"custom_call @mosaic_gpu", text))


def test_kernel_lowers_for_hopper_at_the_papers_sizes_in_one_launch():
    """K = 5 heads x 16,384 rows of the 256-wide policy (the policy loss's candidates), for one
    seed and for two: one kernel launch each, within an H100 SM's shared memory."""
    ks, bs = _params(jax.random.PRNGKey(1), (51, 256, 256, 256, 8))
    heads = lambda a: jnp.stack([a] * 5)  # noqa: E731
    kst, bst = [heads(k) for k in ks], [heads(b) for b in bs]
    run = lambda x, k, b: km.mosaic_mlp(x, k, b, interpret=False)  # noqa: E731
    x = jnp.zeros((5, 16384, 51))
    exact = _cuda_text(jax.vmap(run), x, kst, bst)
    assert _launches(exact) == 1
    two = lambda a: jnp.stack([a, a])  # noqa: E731
    assert _launches(_cuda_text(jax.vmap(jax.vmap(run)), two(x), [two(k) for k in kst],
                                [two(b) for b in bst])) == 1
    assert km.smem_bytes(51, 256, 8, 2) == 180_224
    # a third weight slot fits beside two warpgroups once the output buffer shares the ring's
    three = lambda x, k, b: km.mosaic_mlp(x, k, b, slots=3, interpret=False)  # noqa: E731
    assert _launches(_cuda_text(jax.vmap(three), x, kst, bst)) == 1
    narrow = lambda x, k, b: km.mosaic_mlp(x, k, b, narrow_out=True, interpret=False)  # noqa
    assert _launches(_cuda_text(jax.vmap(narrow), x, kst, bst)) == 1
    # approx_math reaches the kernel: Mish on the approximate special-function instructions
    fast = lambda x, k, b: km.mosaic_mlp(x, k, b, approx_math=True, interpret=False)  # noqa: E731
    text = _cuda_text(jax.vmap(fast), x, kst, bst)
    assert _launches(text) == 1
    assert "ex2.approx" in text and "rsqrt.approx" in text
    assert "ex2.approx" not in exact


def test_policy_forward_runs_the_kernel_the_config_names(monkeypatch):
    """fused_kernel 'mosaic' and 'mosaic_approx' reach policy_forward as the exact and the
    approximate-math kernel (lowered for CUDA: the interpreter's two-warpgroup run can stall)."""
    from esac_mjx.networks import PolicyNet, policy_forward
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")  # the kernel, not the interpreter
    plain = PolicyNet((64, 64), 2, "mish", 16, 20.0, "bf16", False)
    x, t, s = jnp.zeros((5, 2)), jnp.zeros((5,)), jnp.zeros((5, 4))
    params = jax.jit(plain.init)(jax.random.PRNGKey(0), x, t, s)  # jitted: not op by op
    texts = {k: _cuda_text(lambda p, *i, k=k: policy_forward(plain.clone(fused=True, kernel=k), p,
                                                             *i), params, x, t, s)
             for k in ("mosaic", "mosaic_approx")}
    assert all(_launches(v) == 1 for v in texts.values())
    assert "ex2.approx" in texts["mosaic_approx"] and "ex2.approx" not in texts["mosaic"]


def test_shared_memory_count_by_hand():
    # 128 rows: x 128 x 64, h 128 x 256, W_out 256 x 64 (bf16), then the larger of 2 slots of
    # 64 x 256 (bf16) and the output's 128 x 64 (f32), which share their bytes
    assert km.smem_bytes(51, 256, 8, 2) == 2 * (8192 + 32768 + 16384) + max(2 * 32768, 4 * 8192)
    assert km.smem_bytes(51, 256, 8, 3) == 2 * (8192 + 32768 + 16384) + 2 * 49152 < 232_448
    assert km.smem_bytes(51, 256, 8, 4) > 232_448
    assert km.smem_bytes(51, 256, 8, 2, warpgroups=1) == 2 * (4096 + 16384 + 16384) \
        + max(2 * 32768, 4 * 4096)
    # a wide output: its staging buffer is the larger of the two
    assert km.smem_bytes(51, 64, 256, 1, warpgroups=1) == 2 * (4096 + 4096 + 16384) + 4 * 16384


def test_refusals_name_the_value():
    with pytest.raises(ValueError, match=r"hidden layers of one width.*\[128, 64\]"):
        km.check_shapes(51, (128, 64, 8), 2)
    with pytest.raises(ValueError, match=r"\[320, 320\]"):
        km.check_shapes(51, (320, 320, 8), 2)
    with pytest.raises(ValueError, match=r"slots=6.*needs \d+ bytes"):
        km.check_shapes(51, (256, 256, 8), 6)
    with pytest.raises(ValueError, match=r"warpgroups=3"):
        km.check_shapes(51, (256, 256, 8), 2, warpgroups=3)
    with pytest.raises(ValueError,
                       match=r"fused_kernel='mosaic' needs precision in "
                             r"\('bf16', 'bf16_act'\).*tf32"):
        presets.get("quick", fused_sampling=True, fused_kernel="mosaic", precision="tf32")
    with pytest.raises(ValueError, match=r"'mosaic_approx' needs.*hidden=\(96, 64\)"):
        presets.get("quick", fused_sampling=True, fused_kernel="mosaic_approx", precision="bf16",
                    hidden=(96, 64))
    with pytest.raises(ValueError, match=r"hidden=\(96, 64\)"):
        presets.get("quick", fused_sampling=True, fused_kernel="mosaic", precision="bf16",
                    hidden=(96, 64))
    with pytest.raises(ValueError, match=r"fused_kernel='cuda'; allowed: \('triton', 'mosaic', "
                                         r"'mosaic_approx'\)"):
        presets.get("quick", fused_kernel="cuda")


def test_warpgroups_by_launch_size():
    """One 64-row warpgroup a program where 128-row programs would fill at most a quarter of the
    SMs (acting's chains at one seed), two elsewhere (the TD target's a', the policy loss's
    candidates); given values are kept."""
    pick = km.pick_warpgroups
    assert pick(5, 160, 132) == 1      # acting, one seed: 10 programs of 128 rows
    assert pick(16, 160, 132) == 1 and pick(17, 160, 132) == 2   # 32 and 34 programs; 33 a quarter
    assert pick(25, 160, 132) == 2     # acting, five seeds: 50 programs
    assert pick(1, 8192, 132) == 2     # a', one seed: 64 programs
    assert pick(1, 8192, 512) == 1     # the same on 512 SMs
    assert pick(5, 16384, 132) == 2    # the policy loss's candidates
    assert km.mlp_layout(5, 160, None, None) == (1, 3)
    assert km.mlp_layout(5, 16384, None, None) == (2, 2)
    assert km.mlp_layout(5, 160, 2, None) == (1, 2) and km.mlp_layout(5, 160, None, 2) == (2, 2)
    assert km.sm_count() == km.SMS     # a CPU device does not say


def test_interpreted_kernel_picks_one_warpgroup_for_few_rows():
    """Left to pick (warpgroups=None), a launch of 2 MLPs on 70 rows takes 64-row programs and
    a 3-slot ring, and computes what the explicit layout does, to the bit."""
    ks, bs = _params(jax.random.PRNGKey(3), (51, 128, 128, 8))
    x = jax.random.normal(jax.random.PRNGKey(4), (2, 70, 51))
    kst, bst = [jnp.stack([k, 2 * k]) for k in ks], [jnp.stack([b, b]) for b in bs]
    auto = jax.vmap(lambda x_, k_, b_: km.mosaic_mlp(x_, k_, b_))(x, kst, bst)
    given = jax.vmap(lambda x_, k_, b_: km.mosaic_mlp(x_, k_, b_, slots=3, warpgroups=1))(
        x, kst, bst)
    np.testing.assert_array_equal(np.asarray(auto), np.asarray(given))
    _close(auto[1], _reference(x[1], [2 * k for k in ks], bs))


def test_kernel_warpgroups_reaches_both_kernels(monkeypatch):
    """The config's kernel_warpgroups is what the policy's and the critic's kernel calls get (0:
    None, picked per launch); other values are refused, naming the value."""
    from esac_mjx import kernels_chain
    from esac_mjx.networks import (
        critic_forward,
        make_critic_net,
        make_policy_net,
        policy_flow_chain,
        policy_forward,
    )
    seen = []
    fake = lambda x, *a, **k: seen.append(k["warpgroups"]) or jnp.zeros((*x.shape[:-1], 8))  # noqa
    monkeypatch.setattr(km, "mosaic_mlp", fake)
    monkeypatch.setattr(kernels_chain, "mosaic_flow_chain",
                        lambda s, x0, *a, **k: seen.append(k["warpgroups"]) or (x0, x0, x0))
    for value, want in ((0, None), (1, 1), (2, 2)):
        cfg = presets.get("quick", precision="bf16", fused_sampling=True, fused_kernel="mosaic",
                          fused_critic=True, fused_chain=True, hidden=(64, 64),
                          critic_hidden=(64, 64), kernel_warpgroups=value)
        net, critic = make_policy_net(cfg, 3), make_critic_net(cfg)
        x, t, s = jnp.zeros((5, 3)), jnp.zeros((5,)), jnp.zeros((5, 4))
        p = net.init(jax.random.PRNGKey(0), x, t, s)
        q = critic.init(jax.random.PRNGKey(1), s, x)
        seen.clear()
        policy_forward(net, p, x, t, s)
        policy_flow_chain(net, p, s, x, jnp.linspace(1.0, 0.1, 4), (0,))
        critic_forward(critic, q, s, x)
        assert seen == [want] * 3, (value, seen)
    with pytest.raises(ValueError, match=r"kernel_warpgroups=3 is not allowed.*\[0, 1, 2\]"):
        presets.get("quick", kernel_warpgroups=3)
