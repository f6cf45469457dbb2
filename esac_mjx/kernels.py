"""A fused MLP forward kernel (Pallas) for the no-gradient sampling chains.

Why: a T-step chain calls a [256, 256, 256] MLP T times on up to K x B x N_mc rows. Unfused, every
layer writes its (rows, 256) activations to HBM, then reads them back for the activation and the
next matmul, so the chain is bound by memory traffic, not by the tensor cores. The kernel keeps one
block of rows in registers / shared memory through every layer and writes only the d outputs.

`fused_mlp` is forward-only (no VJP): it is used where the chain is under stop_gradient (acting,
the policy loss's candidates, the TD target's a', TIDE's cross-head passes). On CPU it runs in
Pallas' interpreter, which tests use to check it against the plain JAX path."""
from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

_MIN_DIM = 16  # Triton's dot needs every dimension >= 16 and a power of two


def _pow2(n: int) -> int:
    return max(_MIN_DIM, 1 << (int(n) - 1).bit_length())


# Above this x, Mish's tanh(softplus(x)) is 1 to float32 precision: clamp there, not overflow.
MISH_CLAMP = 20.0


def mish(x: jax.Array) -> jax.Array:
    """x tanh(softplus(x)) with one exp: tanh(log(1 + e^x)) = n / (n + 2), n = e^x (e^x + 2)."""
    e = jnp.exp(jnp.minimum(x, MISH_CLAMP))
    n = e * (e + 2.0)
    return x * (n / (n + 2.0))


def _dense(h, w, b, compute_dtype):
    return (jnp.dot(h.astype(compute_dtype), w, preferred_element_type=jnp.float32)
            + b.astype(jnp.float32))


def _kernel(plan: tuple, compute_dtype, tile_loop: bool, x_ref, *refs):
    """plan[i] = 0: layer i in one dot; plan[i] = c > 0: layers i and i + 1 together, layer i's
    output made c columns at a time and contracted at once into layer i + 1's pre-activation, so
    only a (fan_in, c) and a (c, fan_out) slice of the two matrices is live on chip at any time.
    `tile_loop`: the column tiles as a loop (Triton may then stream the weight slices into shared
    memory ahead of use) instead of unrolled code."""
    L = len(plan)
    w_refs, b_refs, o_ref = refs[:L], refs[L:2 * L], refs[-1]
    # Activations are held in the compute dtype between layers: each dot casts its operand to it
    # anyway, so this is the same function (ptxas' register and spill counts did not change).
    h, i = x_ref[...].astype(compute_dtype), 0
    while i < L:
        c = plan[i]
        if c:
            w1, b1, w2 = w_refs[i], b_refs[i], w_refs[i + 1]

            def tile(j, acc, w1=w1, b1=b1, w2=w2, h=h):
                cols = pl.ds(pl.multiple_of(j * c, c), c) if tile_loop else pl.ds(j * c, c)
                t = mish(_dense(h, w1[:, cols], b1[:, cols], compute_dtype))
                return acc + jnp.dot(t.astype(compute_dtype), w2[cols, :],
                                     preferred_element_type=jnp.float32)

            acc = jnp.zeros((h.shape[0], w2.shape[1]), jnp.float32)
            n = w1.shape[1] // c
            if tile_loop:
                acc = jax.lax.fori_loop(0, n, tile, acc)
            else:
                for j in range(n):
                    acc = tile(j, acc)
            h, i = acc + b_refs[i + 1][...].astype(jnp.float32), i + 2
        else:
            h, i = _dense(h, w_refs[i][...], b_refs[i][...], compute_dtype), i + 1
        if i < L:
            h = mish(h).astype(compute_dtype)
    o_ref[...] = h.astype(o_ref.dtype)


def pipeline_stages(compute_dtype, tile_loop: bool) -> int:
    """Triton's software-pipelining depth for the kernel: Pallas' default 3, but 1 for the
    looped tiles in f32, whose 3 (or 2) stages of weight slices need 394 (262) KB of shared memory
    per program, over an H100 SM's 227 KB (benchmarks/triton_report.py; bf16 at 3: 197 KB)."""
    return 1 if tile_loop and jnp.dtype(compute_dtype).itemsize > 2 else 3


def tile_plan(pdims: Sequence[int], itemsize: int, col_tile: int,
              max_bytes: int = 64 << 10) -> tuple:
    """Which layer pairs the kernel runs column-tiled: layer i (with a layer after it) whose padded
    matrix exceeds `max_bytes` in the compute dtype, when col_tile divides its width."""
    plan, i, L = [0] * (len(pdims) - 1), 0, len(pdims) - 1
    while i < L:
        big = pdims[i] * pdims[i + 1] * itemsize > max_bytes
        if (col_tile and big and i + 1 < L and pdims[i + 1] % col_tile == 0
                and pdims[i + 1] > col_tile):
            plan[i], i = col_tile, i + 2
        else:
            i += 1
    return tuple(plan)


@functools.partial(jax.jit, static_argnames=("block_rows", "compute_dtype", "col_tile", "num_warps",
                                             "tile_loop", "num_stages", "interpret"))
def fused_mlp(x: jax.Array, kernels: Sequence[jax.Array], biases: Sequence[jax.Array], *,
              block_rows: int = 128, compute_dtype=jnp.bfloat16, col_tile: int = 64,
              num_warps: int = 8, tile_loop: bool = False, num_stages: int | None = None,
              interpret: bool | None = None) -> jax.Array:
    """Mish MLP forward: x (..., in) -> (..., out), layers given as kernels[i] (a, b), biases[i]
    (b,). Dimensions are zero-padded to powers of two (zeros stay zero through Mish, so padding
    never leaks into real outputs); rows are cut into blocks of `block_rows`, one kernel program
    each. `col_tile` > 0 runs each pair of large layers in column tiles of that width (`tile_plan`);
    0 loads every matrix whole. `num_warps`: threads per program / 32. The defaults (128 rows,
    8 warps) were the fastest in benchmarks/kernel_sweep.py on an H100 (benchmarks/RESULTS.md):
    at 4 warps the kernel spills more registers (its (rows, 256) f32 activations and weight
    slices pass through registers; benchmarks/triton_report.py counts them without a GPU).
    `tile_loop` runs the column tiles as a loop, which Triton software-pipelines over `num_stages`
    buffers in shared memory (None: `pipeline_stages`)."""
    if interpret is None:
        interpret = jax.default_backend() == "cpu"
    lead, fan_in = x.shape[:-1], x.shape[-1]
    out_dim = kernels[-1].shape[1]
    rows = x.reshape(-1, fan_in)
    R = rows.shape[0]
    br = min(block_rows, _pow2(R))
    Rp = -(-R // br) * br
    dims = [fan_in] + [k.shape[1] for k in kernels]
    pdims = [_pow2(d) for d in dims]
    rows = jnp.pad(rows, ((0, Rp - R), (0, pdims[0] - fan_in)))
    # Cast outside the kernel: bf16 halves the on-chip memory a loaded matrix takes (a whole
    # 256 x 256 f32 matrix alone exceeds an H100 SM's shared memory; hence also `col_tile`).
    ks = [jnp.pad(k, ((0, pdims[i] - k.shape[0]), (0, pdims[i + 1] - k.shape[1])))
          .astype(compute_dtype) for i, k in enumerate(kernels)]
    bs = [jnp.pad(b, (0, pdims[i + 1] - b.shape[0]))[None] for i, b in enumerate(biases)]
    plan = tile_plan(pdims, jnp.dtype(compute_dtype).itemsize, col_tile)
    whole = lambda shape: pl.BlockSpec(shape, lambda r: (0, 0))
    out = pl.pallas_call(
        functools.partial(_kernel, plan, compute_dtype, tile_loop),
        out_shape=jax.ShapeDtypeStruct((Rp, pdims[-1]), jnp.float32),
        grid=(Rp // br,),
        in_specs=[pl.BlockSpec((br, pdims[0]), lambda r: (r, 0))]
                 + [whole(k.shape) for k in ks] + [whole(b.shape) for b in bs],
        out_specs=pl.BlockSpec((br, pdims[-1]), lambda r: (r, 0)),
        # Triton, named: jax's default GPU Pallas backend is now Mosaic GPU, which copies every
        # block whole into shared memory (327 KB in bf16 here, over an H100 SM's 227 KB) and so
        # refuses this kernel; Triton loads the weight slices the program indexes.
        compiler_params=pltriton.CompilerParams(
            num_warps=num_warps,
            num_stages=num_stages or pipeline_stages(compute_dtype, tile_loop)),
        interpret=interpret,
    )(rows, *ks, *bs)
    return out[:R, :out_dim].reshape(*lead, out_dim)


def mlp_layers(mlp_params: dict) -> tuple[list[jax.Array], list[jax.Array]]:
    """(kernels, biases) of a flax `networks.MLP` parameter dict, in layer order."""
    names = sorted(mlp_params, key=lambda n: int(n.split("_")[-1]))
    return [mlp_params[n]["kernel"] for n in names], [mlp_params[n]["bias"] for n in names]


def lower_for_cuda(jitted: Any, *args: Any) -> Any:
    """`jitted` traced on `args` and lowered for CUDA, from any machine (not compiled: ptxas is
    not run). Without a GPU, jax >= 0.11's Triton lowering reads the target card from an abstract
    mesh; an H100 is named, whose sm_90 the H200 shares. The arguments then go in as shapes only,
    since an array placed on this machine's devices would name another mesh."""
    device = getattr(jax.sharding, "AbstractDevice", None)
    if device is None or jax.devices()[0].platform == "gpu":
        return jitted.trace(*args).lower(lowering_platforms=("cuda",))
    h100 = device(device_kind="NVIDIA H100 80GB HBM3", num_cores=132, platform="gpu")
    shapes = jax.tree.map(lambda a: jax.ShapeDtypeStruct(jnp.shape(a), jnp.result_type(a))
                          if isinstance(a, jax.Array) else a, args)
    with jax.sharding.use_abstract_mesh(
            jax.sharding.AbstractMesh((1,), ("device",), abstract_device=h100)):
        return jitted.trace(*shapes).lower(lowering_platforms=("cuda",))
