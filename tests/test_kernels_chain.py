"""The whole-chain Hopper kernel (kernels_chain.mosaic_flow_chain): the Euler chain in Pallas' GPU
interpreter against a float64 chain whose MLP rounds the same operands to bf16, its vmap folding,
its lowering for CUDA as one launch at the paper's sizes, and its refusals."""
from __future__ import annotations

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy_reference import np_mlp

from esac_mjx import kernels
from esac_mjx import kernels_chain as kc

D_S, D_A, TEMB = 27, 8, 16   # Ant's state and action, the policy's time embedding


def _bf16(a) -> np.ndarray:
    # in numpy (ml_dtypes' bfloat16, round-to-nearest-even as XLA's): no compile per shape
    return np.asarray(a, np.float32).astype(jnp.bfloat16).astype(np.float64)


@functools.partial(jax.jit, static_argnames=("hidden", "d_a"))  # one compile, not dozens of ops
def _params(key, hidden=128, d_a=D_A):
    dims = (D_S + d_a + TEMB, hidden, hidden, hidden, d_a)
    ks = [jax.random.normal(jax.random.fold_in(key, i), (a, b)) / np.sqrt(a)
          for i, (a, b) in enumerate(zip(dims[:-1], dims[1:]))]
    bs = [0.1 * jax.random.normal(jax.random.fold_in(key, 10 + i), (b,))
          for i, b in enumerate(dims[1:])]
    return ks, bs


def _reference(s, x0, e, ks, bs, points):
    """float64 Euler chain; each step's MLP reads bf16-rounded operands, as the kernel's does."""
    s, x, T = np.float64(s), np.float64(x0), e.shape[0]
    xs, vs = [], []
    for i in range(T):
        inp = np.concatenate([s, x, np.broadcast_to(np.float64(e[i]), (*x.shape[:-1], TEMB))], -1)
        v = np_mlp(inp, ks, bs, operand=_bf16)
        if i in points:
            xs.append(x.copy())
            vs.append(v)
        x = x - v / T
    return x, np.stack(xs), np.stack(vs)


def _close(got, want, tol) -> None:
    err = np.abs(np.asarray(got, np.float64) - want)
    assert got.shape == want.shape and err.max() < tol, (got.shape, want.shape, err.max())


@functools.partial(jax.jit, static_argnames=("lead", "T", "d_a"))
def _inputs(key, lead, T, d_a=D_A):
    s = jax.random.normal(jax.random.fold_in(key, 1), (*lead, D_S))
    x0 = jax.random.normal(jax.random.fold_in(key, 2), (*lead, d_a))
    e = jax.random.normal(jax.random.fold_in(key, 3), (T, TEMB))
    return s, x0, e


@pytest.mark.parametrize("packed", [False, True])
def test_interpreted_chain_matches_float64_and_folds_vmap(packed):
    """One warpgroup (see test_kernels_mosaic); 70 rows pad to a whole program; T = 4 steps of
    6 streamed tiles (the s and [x | e] first-layer tiles; 5 `packed`, [x | e | s]) through 2
    slots, loop trips of 1 step (of 2 `packed`); the points' x and v and the final x. A 3-wide
    action (Hopper's) pads to 8 output columns, at T = 3 (`packed`: 1 slot, where a trip would
    be 2 steps)."""
    key = jax.random.PRNGKey(0)
    pts = (0, 2)
    run = lambda s, x, e, k, b: kc.mosaic_flow_chain(s, x, e, k, b, points=pts,  # noqa: E731
                                                     warpgroups=1, packed=packed)
    ks, bs = _params(key)
    s, x0, e = _inputs(key, (70,), 4)
    for got, want in zip(run(s, x0, e, ks, bs), _reference(s, x0, e, ks, bs, pts)):
        _close(got, want, 2e-3)
    ks3, bs3 = _params(key, d_a=3)
    s3, x3, e3 = _inputs(key, (70,), 3, d_a=3)
    for got, want in zip(run(s3, x3, e3, ks3, bs3), _reference(s3, x3, e3, ks3, bs3, pts)):
        _close(got, want, 2e-3)
    # heads, each with its own weights, time table, states and noise: one grid of 2 chains
    sets = [_params(jax.random.fold_in(key, 100 + h)) for h in range(2)]
    ins = [_inputs(jax.random.fold_in(key, 200 + h), (40,), 4) for h in range(2)]
    stack = lambda xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    out = jax.jit(lambda i, p: jax.vmap(run)(*stack(i), *stack(p)))(ins, sets)
    for h in range(2):
        want = _reference(*ins[h], *sets[h], pts)
        for got, w in zip(out, want):
            _close(np.asarray(got)[h], w, 2e-3)


def test_slots_and_loop_trips():
    """A trip is the fewest steps whose tiles fill whole rounds of slots; the most slots whose
    trip divides T are used."""
    assert [kc.steps_per_trip(9, d) for d in (1, 2, 3, 4)] == [1, 2, 1, 4]
    assert [kc.steps_per_trip(10, d) for d in (1, 2, 3, 4)] == [1, 1, 3, 2]
    assert kc.pick_slots(9, 2, 20) == 2 and kc.pick_slots(9, 2, 19) == 1
    assert kc.pick_slots(9, 3, 19) == 3 and kc.pick_slots(10, 3, 20) == 2
    assert kc.packs(27, 8, 16) and kc.packs(11, 3, 16) and not kc.packs(41, 8, 16)


def _papers_sizes_lowered(**kw) -> str:
    """The chain kernel lowered for CUDA at K = 5 heads x 16,384 rows, T = 20, the 256-wide
    policy and 4 TIDE points (approx_math), vmapped over the heads."""
    H, T = 256, 20
    dims = (D_S + D_A + TEMB, H, H, H, D_A)
    heads = lambda shape: jnp.zeros((5, *shape))  # noqa: E731
    ks = [heads((a, b)) for a, b in zip(dims[:-1], dims[1:])]
    bs = [heads((b,)) for b in dims[1:]]
    run = lambda s, x, e, k, b: kc.mosaic_flow_chain(  # noqa: E731
        s, x, e, k, b, points=(4, 9, 14, 19), interpret=False, approx_math=True, **kw)
    args = (heads((16384, D_S)), heads((16384, D_A)), heads((T, TEMB)), ks, bs)
    return kernels.lower_for_cuda(jax.jit(jax.vmap(run)), *args).as_text()


def test_chain_kernel_lowers_for_hopper_at_the_papers_sizes_in_one_launch():
    """K = 5 heads x 16,384 rows, T = 20, the 256-wide policy, 4 TIDE points: one launch for
    all heads, within an H100 SM's shared memory; the packed first layer (Ant's 27 + 8 + 16
    columns in one tile) and the split one lower to different kernels."""
    H, T = 256, 20
    texts = [_papers_sizes_lowered(packed=pk) for pk in (False, True)]
    assert all(len(re.findall(r"custom_call @mosaic_gpu", t)) == 1 for t in texts)
    assert all("ex2.approx" in t for t in texts) and texts[0] != texts[1]
    assert kc.smem_bytes(T, H, 3, D_A, 2) < kc.SMEM_LIMIT
    assert kc.smem_bytes(T, H, 3, D_A, 3, packed=True) < kc.SMEM_LIMIT


def test_chain_kernel_with_activations_in_registers_lowers_at_the_papers_sizes():
    """registers=True: each hidden layer's bf16 output is the next wgmma's left operand in
    registers (its 64-column K slices), no activation buffer: Mosaic's lowering for CUDA
    accepts the layouts at the paper's sizes, as one launch, 64 KB less shared memory."""
    H, T = 256, 20
    texts = [_papers_sizes_lowered(registers=r) for r in (False, True)]
    assert all(len(re.findall(r"custom_call @mosaic_gpu", t)) == 1 for t in texts)
    assert texts[0] != texts[1]
    assert kc.smem_bytes(T, H, 3, D_A, 2) - kc.smem_bytes(T, H, 3, D_A, 2, registers=True) \
        == 2 * 128 * H


def test_staggered_warpgroups_lower_at_the_papers_sizes():
    """stagger=True (the second warpgroup a layer behind, refilling the ring) lowers as one
    launch at the paper's sizes, in the default layout (2 slots, a kernel other than the
    unstaggered one) and in the registers layout's 4 slots. Its numbers: the interpreter with
    two warpgroups (`benchmarks/interpreter_rings.py`, too slow on 2 cores for the suite)."""
    texts = [_papers_sizes_lowered(stagger=True), _papers_sizes_lowered(),
             _papers_sizes_lowered(stagger=True, registers=True, slots=4)]
    assert all(len(re.findall(r"custom_call @mosaic_gpu", t)) == 1 for t in texts)
    assert texts[0] != texts[1]


def test_the_chain_and_the_mlp_kernels_carry_their_names():
    """Lowered for CUDA, each launch is named (a profile's kernel census tells them apart):
    the whole chain `esac_chain`, the per-layer MLP `esac_mlp`."""
    from esac_mjx import kernels_mosaic as km

    H, T = 64, 4
    dims = (D_S + D_A + TEMB, H, H, H, D_A)
    ks = [jnp.zeros((a, b)) for a, b in zip(dims[:-1], dims[1:])]
    bs = [jnp.zeros((b,)) for b in dims[1:]]
    chain = kernels.lower_for_cuda(
        jax.jit(lambda s, x, e: kc.mosaic_flow_chain(s, x, e, ks, bs, points=(0,),
                                                     interpret=False)),
        jnp.zeros((128, D_S)), jnp.zeros((128, D_A)), jnp.zeros((T, TEMB)))
    mlp = kernels.lower_for_cuda(
        jax.jit(lambda x: km.mosaic_mlp(x, ks, bs, interpret=False)), jnp.zeros((128, dims[0])))
    texts = [lo.as_text(debug_info=True) for lo in (chain, mlp)]
    assert '"esac_chain/' in texts[0] and '"esac_mlp/' not in texts[0]
    assert '"esac_mlp/' in texts[1] and '"esac_chain/' not in texts[1]


def test_shared_memory_count_by_hand():
    # 128 rows: s and [x | e] tiles 128 x 64, h 128 x 256, W_out 256 x 64, 2 slots of 64 x 256
    # (bf16); 3 x 256 biases, 64 output biases, a 20 x 64 time table, x and v out 128 x 8 (f32)
    bf16 = 2 * (2 * 8192 + 32768 + 16384 + 2 * 16384)
    assert kc.smem_bytes(20, 256, 3, 8, 2) == bf16 + 4 * (768 + 64 + 1280 + 2 * 1024)
    # packed: no s tile
    assert kc.smem_bytes(20, 256, 3, 8, 2, packed=True) == bf16 - 2 * 8192 + 4 * 4160


def test_refusals_name_the_value():
    ks, bs = _params(jax.random.PRNGKey(0))
    s, x0, e = _inputs(jax.random.PRNGKey(1), (8,), 4)
    with pytest.raises(ValueError, match=r"points=\(0, 4\)"):
        kc.mosaic_flow_chain(s, x0, e, ks, bs, points=(0, 4))
    with pytest.raises(ValueError, match=r"got obs 70, action 8, time_embed_dim 16"):
        kc.check_shapes(70, 8, 16, (256, 256, 8), 20, 2)
    with pytest.raises(ValueError, match=r"\[256, 128\]"):
        kc.check_shapes(27, 8, 16, (256, 128, 8), 20, 2)
    with pytest.raises(ValueError, match=r"slots=3"):
        kc.check_shapes(27, 8, 16, (256, 256, 8), 20, 3)
    with pytest.raises(ValueError, match=r"the 9 weight tiles.*divides T=19.*slots=2"):
        kc.check_shapes(27, 8, 16, (256, 256, 256, 8), 19, 2, packed=True)
    kc.check_shapes(27, 8, 16, (256, 256, 256, 8), 19, 2)   # split: 10 tiles, 1-step trips
    with pytest.raises(ValueError, match=r"obs \+ action \+ time_embed_dim <= 64; got 41 \+ 8"):
        kc.check_shapes(41, 8, 16, (256, 256, 256, 8), 20, 2, packed=True)
    with pytest.raises(ValueError, match=r"slots=4.*needs \d+ bytes"):
        kc.check_shapes(27, 8, 16, (256, 256, 256, 8), 20, 4)
    assert kc.tiles_per_step((256, 256, 256, 8)) == 10 and kc.tiles_per_step((64, 64, 3)) == 3
    assert kc.tiles_per_step((256, 256, 256, 8), packed=True) == 9


def test_sampling_chains_run_whole_under_fused_chain(monkeypatch):
    """fused_chain=True: sample_heads runs each head's flow chain as one kernels_chain launch,
    and its actions and TIDE trajectory (x, time, v at each point, in TIDE order) are the
    per-step mosaic path's; both interpreted, one warpgroup (picked: few rows)."""
    from esac_mjx import presets
    from esac_mjx.backbones import make_generative, sample_heads
    from esac_mjx.networks import init_stacked, make_policy_net

    calls = []
    whole = kc.mosaic_flow_chain
    monkeypatch.setattr(kc, "mosaic_flow_chain",
                        lambda *a, **k: calls.append(k["points"]) or whole(*a, **k))
    out = []
    for chain in (False, True):
        cfg = presets.get("quick", precision="bf16", fused_sampling=True, fused_kernel="mosaic",
                          fused_chain=chain, hidden=(64, 64), denoise_steps=4)
        net, gen = make_policy_net(cfg, 3), make_generative(cfg)
        # jitted: one compile each instead of dozens of eager ops
        params = jax.jit(lambda k: init_stacked(net, k, cfg.num_heads, jnp.zeros((1, 3)),
                                                jnp.zeros((1,)), jnp.zeros((1, 6))))(
            jax.random.PRNGKey(0))
        s = jax.random.normal(jax.random.PRNGKey(2), (5, 1, 6))
        out.append(jax.jit(lambda p, s, k: sample_heads(gen, net, p, s, k, (5, 7, 3)))(
            params, s, jax.random.PRNGKey(1)))
    assert calls == [(0, 1, 2, 3)]  # once, for all heads; TIDE's points n = 0..3 are calls 3..0
    (a0, t0), (a1, t1) = out
    assert a1.shape == (cfg.num_heads, 5, 7, 3) and t1.x.shape == (cfg.num_heads, 4, 5, 7, 3)
    np.testing.assert_allclose(np.asarray(t1.time), np.asarray(t0.time))
    for got, want in ((a1, a0), (t1.x, t0.x), (t1.pred, t0.pred)):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=2e-3)
    x1 = np.asarray(t1.x)
    assert float(np.abs(x1[:, 0] - x1[:, -1]).max()) > 0.1  # the points differ


def test_fused_chain_refusals_name_the_values():
    from esac_mjx import presets

    with pytest.raises(ValueError, match=r"fused_chain=True needs.*fused_kernel='triton'"):
        presets.get("quick", precision="bf16", fused_sampling=True, fused_chain=True)
    with pytest.raises(ValueError, match=r"fused_chain=True needs.*backbone='diffusion'"):
        presets.get("quick", backbone="diffusion", precision="bf16", fused_sampling=True,
                    fused_kernel="mosaic", fused_chain=True)
    from esac_mjx.agent import Agent
    chain = presets.get("quick", precision="bf16", fused_sampling=True, fused_kernel="mosaic",
                        fused_chain=True)
    with pytest.raises(ValueError, match=r"got obs 244, action 17"):  # Humanoid's, at build time
        Agent(chain, 244, 17, 100)
    with pytest.raises(ValueError, match=r"prior_scale=0.5"):
        presets.get("quick", precision="bf16", fused_sampling=True, fused_kernel="mosaic",
                    fused_chain=True, prior_scale=0.5)


def test_chain_layout_by_launch_size():
    """Left to pick, a launch whose 128-row programs would fill at most a quarter of the SMs
    (acting's 5 heads x 160 rows) takes 64-row ones; the TD target's a' and the policy loss's
    candidates keep 2 warpgroups; the ring is 2 slots (one-step trips of the split layout's 10
    tiles; the packed layout's 9 make them two steps), fewer where T needs it; given values are
    kept."""
    dims, widths = (D_S, D_A, TEMB), (256, 256, 256, D_A)
    lay = lambda G, R, T=20, slots=None, wgs=None, packed=False: kc.chain_layout(  # noqa: E731
        G, R, dims, widths, T, slots, wgs, False, packed)
    assert lay(5, 160) == (1, 2) and lay(1, 8192) == (2, 2) and lay(5, 16384) == (2, 2)
    assert kc.steps_per_trip(kc.tiles_per_step(widths), 2) == 1
    assert kc.steps_per_trip(kc.tiles_per_step(widths, packed=True), 2) == 2
    assert lay(5, 160, T=19, packed=True) == (1, 1)   # 2-step trips do not divide 19
    assert lay(5, 160, wgs=2) == (2, 2) and lay(5, 160, slots=3, packed=True) == (1, 3)
    with pytest.raises(ValueError, match=r"slots=4.*needs \d+ bytes"):
        lay(5, 16384, slots=4)


def test_interpreted_chain_picks_one_warpgroup_for_few_rows():
    """Left to pick, 70 rows run 64-row programs, the explicit layout's result to the bit; and
    the lowering at about acting's size (one chain of 1,000 rows: 8 programs of 128) is the
    explicit 1-warpgroup kernel's."""
    key = jax.random.PRNGKey(5)
    ks, bs = _params(key)
    s, x0, e = _inputs(key, (70,), 4)
    auto = kc.mosaic_flow_chain(s, x0, e, ks, bs, points=(1,))
    given = kc.mosaic_flow_chain(s, x0, e, ks, bs, points=(1,), warpgroups=1, slots=2)
    for a, g in zip(auto, given):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(g))
    _close(auto[0], _reference(s, x0, e, ks, bs, (1,))[0], 2e-3)
    H, T = 256, 20
    dims = (D_S + D_A + TEMB, H, H, H, D_A)
    kz = [jnp.zeros((a, b)) for a, b in zip(dims[:-1], dims[1:])]
    bz = [jnp.zeros((b,)) for b in dims[1:]]
    args = (jnp.zeros((1000, D_S)), jnp.zeros((1000, D_A)), jnp.zeros((T, TEMB)), kz, bz)
    text = lambda **kw: kernels.lower_for_cuda(jax.jit(  # noqa: E731
        lambda *a: kc.mosaic_flow_chain(*a, points=(19,), interpret=False, **kw)), *args
        ).as_text()
    picked = text()
    assert len(re.findall(r"custom_call @mosaic_gpu", picked)) == 1
    assert picked == text(warpgroups=1, slots=2) != text(warpgroups=2, slots=2)
