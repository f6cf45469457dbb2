"""The fused Pallas MLP (interpreted on CPU) computes the plain JAX path's function."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy_reference import np_mlp

from esac_mjx import kernels, presets
from esac_mjx.agent import Agent, Batch
from esac_mjx.networks import MLP, PolicyNet, policy_forward


def test_mish_matches_definition():
    x = jnp.linspace(-30.0, 60.0, 2001)
    ref = np.asarray(x, np.float64) * np.tanh(np.logaddexp(0.0, np.asarray(x, np.float64)))
    np.testing.assert_allclose(np.asarray(kernels.mish(x)), ref, rtol=2e-6, atol=2e-6)


@pytest.mark.parametrize("rows,fan_in,hidden,out", [(37, 11, (32, 24), 3), (130, 20, (64,), 6)])
def test_fused_mlp_matches_flax(rows, fan_in, hidden, out):
    x = jax.random.normal(jax.random.PRNGKey(0), (rows, fan_in))
    net = MLP(hidden, out, "mish", "float32")
    params = jax.jit(net.init)(jax.random.PRNGKey(1), x)  # jitted: not op by op
    ks, bs = kernels.mlp_layers(params["params"])
    ref = np.asarray(jax.jit(net.apply)(params, x))
    f32 = np.asarray(kernels.fused_mlp(x, ks, bs, block_rows=32, compute_dtype=jnp.float32))
    np.testing.assert_allclose(f32, ref, rtol=1e-5, atol=1e-5)
    bf = np.asarray(kernels.fused_mlp(x, ks, bs, block_rows=32))
    assert np.abs(bf - ref).max() < 3e-2 * np.abs(ref).max()


def test_tile_plan_pairs_large_layers():
    # [64 -> 256 -> 256 -> 256 -> 16] at 2 bytes: the two 256 x 256 matrices (128 KB) are large;
    # layer 1 is tiled with layer 2 as its partner, layer 3 (256 x 16) stays whole.
    assert kernels.tile_plan([64, 256, 256, 256, 16], 2, 64) == (0, 64, 0, 0)
    assert kernels.tile_plan([64, 256, 256, 256, 16], 2, 0) == (0, 0, 0, 0)
    assert kernels.tile_plan([16, 16], 4, 64) == (0,)  # no partner layer: never tiled


def test_column_tiled_kernel_matches_numpy_float64():
    rng = np.random.default_rng(3)
    dims = [11, 256, 256, 256, 5]
    ks = [rng.normal(0, 1 / np.sqrt(a), (a, b)) for a, b in zip(dims[:-1], dims[1:])]
    bs = [rng.normal(0, 0.1, b) for b in dims[1:]]
    x = rng.normal(size=(70, dims[0]))
    h = np_mlp(x, ks, bs)
    f32 = lambda a: [jnp.asarray(v, jnp.float32) for v in a]
    assert kernels.tile_plan([16, 256, 256, 256, 16], 4, 64) == (0, 64, 0, 0)
    for tile, loop in ((0, False), (64, False), (64, True)):
        out = kernels.fused_mlp(jnp.asarray(x, jnp.float32), f32(ks), f32(bs), block_rows=32,
                                compute_dtype=jnp.float32, col_tile=tile, tile_loop=loop)
        np.testing.assert_allclose(np.asarray(out, np.float64), h, rtol=1e-4, atol=1e-4)


def policy_sized_layers():
    """Kernels and biases of the Ant policy MLP, 51 -> 256 -> 256 -> 256 -> 8 (values irrelevant
    to lowering)."""
    dims = [51, 256, 256, 256, 8]
    return ([jnp.ones((a, b)) for a, b in zip(dims[:-1], dims[1:])],
            [jnp.ones((b,)) for b in dims[1:]])


@pytest.mark.parametrize("compute_dtype,col_tile",
                         [(jnp.bfloat16, 64), (jnp.float32, 64), (jnp.bfloat16, 0)])
def test_kernel_lowers_for_cuda_through_triton(compute_dtype, col_tile):
    """Cross-lowering on this CPU machine runs Pallas' whole GPU lowering (not the PTX compile):
    the policy-sized kernel must become a Triton call. jax's default GPU backend (Mosaic GPU)
    refuses it: it would stage every block whole in shared memory (327 KB in bf16)."""
    ks, bs = policy_sized_layers()
    f = lambda x, k, b: kernels.fused_mlp(x, k, b, compute_dtype=compute_dtype, col_tile=col_tile,
                                          interpret=False)
    text = kernels.lower_for_cuda(jax.jit(f), jnp.ones((1024, 51)), ks, bs).as_text()
    assert "xla.gpu.triton" in text


def test_triton_ir_holds_the_tiled_dots_and_num_warps_reaches_the_call():
    """What benchmarks.triton_report compiles: the Triton IR of the policy-sized kernel. Tiled
    (col_tile 64), the 256 -> 256 -> 256 pair is 4 tiles of 2 dots, so 1 + 8 + 1 dots; whole, one
    dot per layer. num_warps must reach the Triton call's backend config."""
    import re

    from benchmarks.triton_report import triton_ir
    ks, bs = policy_sized_layers()
    x = jnp.ones((512, 51))
    for tile, loop, dots in ((64, False, 10), (0, False, 4), (64, True, 4)):
        (ir,) = triton_ir(lambda x_: kernels.fused_mlp(x_, ks, bs, col_tile=tile, tile_loop=loop,
                                                       interpret=False), x)
        assert ir.count("tt.dot") == dots and "tt.func" in ir
        # looped tiles: 2 dots in one loop body, not 4 x 2 unrolled
        assert ("scf.for" in ir) == loop
    for nw in (4, 8):
        f = jax.jit(lambda x_: kernels.fused_mlp(x_, ks, bs, num_warps=nw, interpret=False))
        text = kernels.lower_for_cuda(f, x).as_text()
        assert re.findall(r"num_warps = (\d+) : i32", text) == [str(nw)]
    # looped f32 tiles pipeline over 1 stage (3 would need 394 KB of shared memory), bf16 over 3
    for cd, stages in ((jnp.float32, 1), (jnp.bfloat16, 3)):
        f = jax.jit(lambda x_: kernels.fused_mlp(x_, ks, bs, compute_dtype=cd, tile_loop=True,
                                                 interpret=False))
        text = kernels.lower_for_cuda(f, x).as_text()
        assert re.findall(r"num_stages = (\d+) : i32", text) == [str(stages)]


@pytest.mark.parametrize("kernel,chain,call,precision", [
    ("triton", False, r"custom_call @__gpu\$xla\.gpu\.triton", "bf16"),
    ("mosaic", False, r"custom_call @mosaic_gpu", "bf16_act"),
    ("mosaic", True, r"custom_call @mosaic_gpu", "bf16")])
def test_fused_training_epoch_lowers_for_cuda_with_one_kernel_per_pass(monkeypatch, kernel,
                                                                        chain, call, precision):
    """The whole epoch program of a fused_sampling config, lowered for CUDA here as on a GPU
    (the kernels read the default backend to choose their interpreter): each of the four
    no-gradient policy passes (acting chains, TIDE's cross-head passes, the TD target's a', the
    policy loss's candidates, inside value_and_grad) is one kernel call, Triton's or Mosaic's;
    with fused_chain the three chains are each one whole-chain launch, not one per step. A
    Mosaic kernel takes bf16_act too (its XLA parts then hold bf16 activations)."""
    import re

    from conftest import abstract_state

    from esac_mjx import envs
    from esac_mjx.train import make_train
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")  # as on a GPU, from the start
    cfg = presets.get("quick", fused_sampling=True, fused_kernel=kernel, precision=precision,
                      hidden=(64, 64), fused_chain=chain)
    tr = make_train(cfg, envs.make_env("point_mass_jax"), num_envs=2, episode_length=10,
                    num_timesteps=200, num_eval_envs=2)
    text = kernels.lower_for_cuda(tr._epoch, abstract_state(tr, 1), 2).as_text()
    assert len(re.findall(call, text)) == 4
    if kernel == "mosaic":  # a step kernel reads x and 5 weight arrays, a chain s, x0, e and 5
        operands = [len(a.split(",")) for a in re.findall(call + r"\w*\(([^)]*)\)", text)]
        assert sorted(operands) == ([6, 8, 8, 8] if chain else [6] * 4), operands


def test_policy_forward_fused_equals_apply_under_vmap():
    """Stacked heads through vmap (the way sample_heads calls it), random inputs."""
    cfg = presets.get("quick", hidden=(32, 32))
    plain = PolicyNet(cfg.hidden, 2, "mish", cfg.time_embed_dim, 20.0, "tf32", False)
    fused = plain.clone(fused=True)
    k = jax.random.split(jax.random.PRNGKey(3), 4)
    x, t, s = (jax.random.normal(k[0], (3, 5, 2)), jax.random.uniform(k[1], (3, 5)),
               jax.random.normal(k[2], (3, 5, 4)))
    # jitted: one compile each instead of dozens of eager ops
    params = jax.jit(jax.vmap(lambda kk: plain.init(kk, x[0], t[0], s[0])))(
        jax.random.split(k[3], 3))
    a = jax.jit(jax.vmap(lambda p, *i: policy_forward(plain, p, *i)))(params, x, t, s)
    b = jax.jit(jax.vmap(lambda p, *i: policy_forward(fused, p, *i)))(params, x, t, s)
    np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-5)


def test_fused_sampling_agent_acts_like_plain():
    """TIDE acting (chains + cross-head passes) with and without the kernel: same action."""
    base = presets.get("quick", hidden=(16, 16), num_heads=3, denoise_steps=4, num_particles=4)
    obs = jax.random.normal(jax.random.PRNGKey(0), (2, 4))
    out = []
    for fused in (False, True):
        ag = Agent(base.replace(fused_sampling=fused), 4, 2, 100)
        # init jitted: op by op it dispatches (and compiles) dozens of ops
        st, ex = jax.jit(ag.init)(jax.random.PRNGKey(1)), ag.init_explore(jax.random.PRNGKey(2), 2)
        a, ex, info = jax.jit(ag.act)(st, ex, obs, jax.random.PRNGKey(4))
        out.append((np.asarray(a), np.asarray(info["delta_traj"])))
        if fused:  # the policy loss samples its candidates through the kernel inside value_and_grad
            batch = Batch(obs, jnp.zeros((2, 2)), jnp.ones(2), obs, jnp.zeros(2))
            st2, m = jax.jit(ag.policy_step)(st, batch, jax.random.PRNGKey(5))
            plain_st, pm = jax.jit(Agent(base, 4, 2, 100).policy_step)(st, batch,
                                                                       jax.random.PRNGKey(5))
            np.testing.assert_allclose(float(m["policy_loss"]), float(pm["policy_loss"]), rtol=1e-4)
    np.testing.assert_allclose(out[1][0], out[0][0], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out[1][1], out[0][1], rtol=1e-4, atol=1e-5)


def test_fused_sampling_needs_mish_and_fast_precision():
    with pytest.raises(ValueError, match="fused_sampling=True needs"):
        presets.get("quick", fused_sampling=True, precision="float32")
    # bf16 activations beside the kernel: with a Mosaic kernel only (Triton's takes its operands)
    with pytest.raises(ValueError, match=r"precision in \('tf32', 'bf16'\) with fused_kernel="
                                         r"'triton' \(got.*precision='bf16_act'"):
        presets.get("quick", fused_sampling=True, precision="bf16_act")
    assert presets.get("quick", fused_sampling=True, fused_kernel="mosaic",
                       precision="bf16_act").mosaic_sampling
    with pytest.raises(ValueError, match="activation='relu'"):
        presets.get("quick", fused_sampling=True, activation="relu")
