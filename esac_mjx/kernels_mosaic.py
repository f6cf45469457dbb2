"""The Mish MLP forward of the sampling chains as a Hopper kernel (Pallas, Mosaic GPU backend).

Why a second kernel: the Triton one (`kernels.fused_mlp`) passes its weights through registers,
needs all 255 of them and fits one program per SM, so inside training it lost to XLA. This one is
written for the chip: each program takes 128 rows, two warpgroups of 64 rows each (64 rows, one
warpgroup, where a launch has too few rows to keep the SMs busy: `pick_warpgroups`), and keeps
their activations on chip through every layer (registers for the f32 accumulators, shared memory
for the bf16 operand of the next layer). The weights stream from L2 into a ring of shared-memory
slots by the bulk-copy engine (TMA) while the tensor cores work on the slot before (wgmma: bf16
operands, f32 accumulation), and both warpgroups read each slot, so a weight tile loaded once
serves 128 rows. Only the d_out outputs go back to HBM.

Layout: hidden layers of one width H (a multiple of 64, at most 256: a 64 x H f32 accumulator
takes H / 2 registers per thread); the input and output widths are padded to multiples of 64 (zero
weights: padding never reaches a real output, as Mish(0) = 0). Weights of several MLPs (heads,
seeds) run in one launch: the grid is (MLP, row block), and `jax.vmap` over the weights folds into
that axis (`custom_vmap`) rather than looping.

On CPU the kernel runs in Pallas' GPU interpreter (which simulates shared memory, the copy engine
and barriers), which the tests use against a float64 MLP; `jax.jit(...).lower(lowering_platforms=
("cuda",))` checks that it lowers for the GPU without one."""
from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

from esac_mjx.config import MOSAIC_HIDDEN_STEP, MOSAIC_MAX_HIDDEN, mosaic_hidden_ok
from esac_mjx.kernels import MISH_CLAMP, mish

ROWS = 64          # rows per warpgroup: the M of one wgmma
WARPGROUPS = 2     # per program, by default: 128 rows share each weight tile
TILE_K = MOSAIC_HIDDEN_STEP  # rows of a streamed weight tile: one 128-byte swizzle line of bf16
MAX_HIDDEN = MOSAIC_MAX_HIDDEN  # a 64 x 256 f32 accumulator is 128 registers per thread
SMEM_LIMIT = 232_448  # bytes of shared memory an H100 SM gives one program
SMS = 132  # streaming multiprocessors of an H100 / H200 SXM, where the device does not say
MLP_SLOTS = {1: 3, 2: 2}  # mosaic_mlp's weight ring by warpgroups, where not given
_DT = jnp.bfloat16


def sm_count() -> int:
    """Streaming multiprocessors of the default device (`SMS` where it does not say, as on CPU)."""
    return int(getattr(jax.devices()[0], "core_count", 0) or SMS)


def pick_warpgroups(chains: int, rows: int, sms: int) -> int:
    """Warpgroups per program for a launch of `chains` problems of `rows` rows each on `sms` SMs:
    1 where 128-row programs (2 warpgroups) would number at most a quarter of the SMs, else 2.
    A 64-row program does half a 128-row one's MMA and Mish, which pays only where the launch
    is latency-bound and SMs sit idle: on an H200 a 20-step chain of 5 x 160 rows (10 programs)
    ran 1.08x faster with one warpgroup (the per-step kernel 1.15x), one of 5 x 1,640 rows (65
    programs) 0.85x (1.03x) (benchmarks/RESULTS.md)."""
    return 1 if chains * -(-rows // (2 * ROWS)) <= sms // 4 else 2


def _pad64(n: int) -> int:
    return -(-int(n) // TILE_K) * TILE_K


def _pad8(n: int) -> int:  # 8 f32 = 32 bytes, a width the bulk copy takes
    return -(-int(n) // 8) * 8


def _swizzled() -> tuple:
    """bf16 operand tiles as wgmma reads them: 8-row tiles of one 128-byte swizzle line."""
    return (plgpu.TilingTransform((8, 128 // 2)), plgpu.SwizzleTransform(128))


def smem_bytes(d_in: int, hidden: int, d_out: int, slots: int, warpgroups: int = WARPGROUPS
               ) -> int:
    """Shared memory of one program's buffers, barriers and biases aside (the check before
    lowering: an H100 SM has 227 KB). The weight ring and the f32 output staging buffer share
    theirs (scoped one after the other)."""
    rows = ROWS * warpgroups
    fixed = 2 * (rows * _pad64(d_in) + rows * hidden + hidden * _pad64(d_out))
    return fixed + max(2 * slots * TILE_K * hidden, 4 * rows * _pad64(d_out))


def mish_rsqrt(x: jax.Array) -> jax.Array:
    """`kernels.mish` with e^x as 2^(x log2 e) and its division as a squared reciprocal square
    root, x n rsqrt(n + 2)^2 (n + 2 >= 2 > 0), so that under `approx_math` both transcendentals
    are one approximate special-function instruction each (ex2.approx, rsqrt.approx: ~2^-22
    relative error, below the bf16 rounding of the activation that follows). Mosaic GPU has no
    approximate division, and its approximate exp calls an exact exp2."""
    e = jnp.exp2(jnp.minimum(x, MISH_CLAMP) * 1.4426950408889634)
    n = e * (e + 2.0)
    r = jax.lax.rsqrt(n + 2.0)
    return x * (n * (r * r))


def _columns(ref, interpreted: bool) -> jax.Array:
    """A per-column vector (a bias) in the layout that broadcasts over a wgmma accumulator's rows
    (layout inference cannot find it alone). The interpreter takes the plain read."""
    if interpreted:
        return ref[...]
    return plgpu.load(ref, (), layout=plgpu.Layout.WGMMA.reduce(0))


def _body(n_hidden: int, slots: int, wgs: int, approx: bool, interpreted: bool, x_g, *refs):
    """One program: rows [r * 64 wgs, (r + 1) * 64 wgs) of MLP g. It writes o_g's width of the
    output: the padded 64 columns, or (narrow_out) d_out rounded up to 8."""
    w_g, (w_out_g, b_g, b_out_g, o_g) = refs[:n_hidden], refs[n_hidden:n_hidden + 4]
    x_s, h_s, w_out_s, b_s, b_out_s, full, empty, fixed = refs[n_hidden + 4:]
    g, r, wg = jax.lax.axis_index("g"), jax.lax.axis_index("r"), jax.lax.axis_index("wg")
    mine = pl.ds(wg * ROWS, ROWS)
    hidden = h_s.shape[1]

    @pl.when(wg == 0)
    def _start():  # one warpgroup issues every copy; both wait on the barriers
        plgpu.copy_gmem_to_smem(x_g.at[g, pl.ds(r * ROWS * wgs, ROWS * wgs)], x_s,
                                fixed.at[0])
        plgpu.copy_gmem_to_smem(w_out_g.at[g], w_out_s, fixed.at[1])
        plgpu.copy_gmem_to_smem(b_g.at[g], b_s, fixed.at[2])
        plgpu.copy_gmem_to_smem(b_out_g.at[g], b_out_s, fixed.at[3])

    # The weight ring and the output staging buffer are never live together: scoped one after
    # the other, they share shared memory, which leaves room for a third slot at two warpgroups.
    pl.run_scoped(functools.partial(_hidden_layers, w_g, x_s, h_s, b_s, full, empty, fixed,
                                    slots, approx, interpreted, g, wg),
                  plgpu.SMEM((slots, TILE_K, hidden), _DT, transforms=_swizzled()),
                  collective_axes="wg")
    plgpu.barrier_wait(fixed.at[1])
    plgpu.barrier_wait(fixed.at[3])

    def store(o_s):
        o_s[mine] = output_layer(h_s.at[mine], w_out_s, b_out_s, interpreted)[:, :o_s.shape[1]]
        plgpu.commit_smem()
        row0 = r * ROWS * wgs + wg * ROWS
        plgpu.copy_smem_to_gmem(o_s.at[mine], o_g.at[g, pl.ds(row0, ROWS)])
        plgpu.wait_smem_to_gmem(0)

    pl.run_scoped(store, plgpu.SMEM((ROWS * wgs, o_g.shape[2]), jnp.float32),
                  collective_axes="wg")


def output_layer(lhs, w_out_s, b_out_s, interpreted: bool) -> jax.Array:
    """This warpgroup's rows of the last layer, lhs @ W_out + b_out, in f32 registers; lhs its
    activations, in shared memory (its rows of the buffer) or in registers."""
    def run(acc):
        plgpu.wgmma(acc, lhs, w_out_s)
        plgpu.wgmma_wait(0)
        return acc[...]
    acc = pl.run_scoped(run, plgpu.ACC((ROWS, w_out_s.shape[1]), jnp.float32))
    bias = _columns(b_out_s.at[0], interpreted)
    return acc + jax.lax.broadcast_in_dim(bias, acc.shape, [1])


def _hidden_layers(w_g, x_s, h_s, b_s, full, empty, fixed, slots: int, approx: bool,
                   interpreted: bool, g, wg, ring) -> None:
    """The hidden layers of one program's rows, their weights streamed through `ring`; their
    activations end in h_s."""
    mine = pl.ds(wg * ROWS, ROWS)
    # Every streamed tile in order: layer l's K rows, TILE_K at a time.
    tiles = [(layer, k) for layer in range(len(w_g)) for k in range(w_g[layer].shape[1] // TILE_K)]

    def issue(i: int) -> None:
        layer, k = tiles[i]
        plgpu.copy_gmem_to_smem(w_g[layer].at[g, pl.ds(k * TILE_K, TILE_K)], ring.at[i % slots],
                                full.at[i % slots])

    def release(i: int) -> None:
        """This warpgroup is done reading tile i; once both are, its slot takes tile i + slots."""
        plgpu.barrier_arrive(empty.at[i % slots])
        if i + slots < len(tiles):
            @pl.when(wg == 0)
            def _refill():
                plgpu.barrier_wait(empty.at[i % slots])
                issue(i + slots)

    @pl.when(wg == 0)
    def _fill():
        for i in range(min(slots, len(tiles))):
            issue(i)

    plgpu.barrier_wait(fixed.at[0])
    plgpu.barrier_wait(fixed.at[2])
    i, hidden = 0, h_s.shape[1]
    for layer in range(len(w_g)):
        src = x_s if layer == 0 else h_s
        n_k = w_g[layer].shape[1] // TILE_K

        def run_layer(acc, i0=i, src=src, n_k=n_k):
            # Each MMA is waited for before the next barrier: keeping one in flight instead
            # measured 3% slower (the other warpgroup already fills the gaps).
            for k in range(n_k):
                plgpu.barrier_wait(full.at[(i0 + k) % slots])
                plgpu.wgmma(acc, src.at[mine, pl.ds(k * TILE_K, TILE_K)], ring.at[(i0 + k) % slots])
                plgpu.wgmma_wait(0)
                release(i0 + k)
            return acc[...]

        acc = pl.run_scoped(run_layer, plgpu.ACC((ROWS, hidden), jnp.float32))
        i += n_k
        bias = _columns(b_s.at[layer], interpreted)
        # Only this warpgroup's rows: the other's may still be read by its own wgmma.
        act = mish_rsqrt if approx else mish
        h_s[mine] = act(acc + jax.lax.broadcast_in_dim(bias, acc.shape, [1])).astype(_DT)
        plgpu.commit_smem()  # the stores, before the tensor cores read them

    @pl.when(wg == 0)
    def _drain():  # each slot's last reads (no refill waited for them), before the scope ends
        for slot in range(min(slots, len(tiles))):
            plgpu.barrier_wait(empty.at[slot])


def _grouped(x: jax.Array, kernels: Sequence[jax.Array], biases: Sequence[jax.Array],
             slots: int | None, wgs: int | None, approx: bool, narrow: bool, interpret
             ) -> jax.Array:
    """x (G, R, d_in), kernels[i] (G, a, b), biases[i] (G, b) -> (G, R, d_out) in f32."""
    G, R, d_in = x.shape
    wgs, slots = mlp_layout(G, R, slots, wgs)
    check_shapes(d_in, [k.shape[2] for k in kernels], slots, wgs)
    hidden, d_out = kernels[0].shape[2], kernels[-1].shape[2]
    n_hidden = len(kernels) - 1
    block = ROWS * wgs
    Rp, dip, dop = -(-R // block) * block, _pad64(d_in), _pad64(d_out)
    xs = jnp.pad(x, ((0, 0), (0, Rp - R), (0, dip - d_in))).astype(_DT)
    ws = [jnp.pad(kernels[0], ((0, 0), (0, dip - d_in), (0, 0))).astype(_DT)]
    ws += [k.astype(_DT) for k in kernels[1:-1]]
    w_out = jnp.pad(kernels[-1], ((0, 0), (0, 0), (0, dop - d_out))).astype(_DT)
    b = jnp.stack([bb.astype(jnp.float32) for bb in biases[:-1]], axis=1)      # (G, L, H)
    b_out = jnp.pad(biases[-1].astype(jnp.float32), ((0, 0), (0, dop - d_out)))[:, None]
    sw = _swizzled()
    call = launch(
        functools.partial(_body, n_hidden, slots, wgs, approx, bool(interpret)),
        out_type=jax.ShapeDtypeStruct((G, Rp, _pad8(d_out) if narrow else dop), jnp.float32),
        scratch_types=[
            plgpu.SMEM((block, dip), _DT, transforms=sw),
            plgpu.SMEM((block, hidden), _DT, transforms=sw),
            plgpu.SMEM((hidden, dop), _DT, transforms=sw),
            plgpu.SMEM((n_hidden, hidden), jnp.float32),
            plgpu.SMEM((1, dop), jnp.float32),
            plgpu.Barrier(num_barriers=slots),
            plgpu.Barrier(num_arrivals=wgs, num_barriers=slots),
            plgpu.Barrier(num_barriers=4),
        ],
        grid=(G, Rp // block), wgs=wgs, approx=approx, interpret=interpret)
    return call(xs, *ws, w_out, b, b_out)[:, :R, :d_out]


def launch(body, *, out_type, scratch_types, grid: tuple[int, int], wgs: int, approx: bool,
           interpret, name: str = "esac_mlp"):
    """`body` as a Mosaic GPU kernel over grid (MLP "g", row block "r") with `wgs` warpgroups
    ("wg") per program, in warpgroup semantics; `approx` compiles with approx_math. The kernel
    is named `name` (where this jax's Mosaic mesh takes one), so a profile tells the whole-chain
    launches from the per-layer MLP ones."""
    named = ({"kernel_name": name}
             if "kernel_name" in getattr(plgpu.Mesh, "__dataclass_fields__", {}) else {})
    return plgpu.kernel(
        body, out_type=out_type, scratch_types=scratch_types, grid=grid, grid_names=("g", "r"),
        num_threads=wgs, thread_name="wg",
        compiler_params=plgpu.CompilerParams(
            lowering_semantics=plgpu.LoweringSemantics.Warpgroup, approx_math=approx),
        interpret=interpret, **named)


def check_hidden(kernel: str, widths: Sequence[int]) -> list[int]:
    """widths' hidden layers, or a ValueError naming `kernel` if the Mosaic kernels cannot run
    them (config.mosaic_hidden_ok's rule)."""
    hidden = list(widths[:-1])
    if not mosaic_hidden_ok(hidden):
        raise ValueError(f"{kernel} needs hidden layers of one width, a multiple of {TILE_K} up "
                         f"to {MAX_HIDDEN}; got {hidden}")
    return hidden


def check_shapes(d_in: int, widths: Sequence[int], slots: int, warpgroups: int = WARPGROUPS
                 ) -> None:
    """ValueError naming what the kernel cannot run: hidden widths that differ, are not a multiple
    of 64 or exceed 256; fewer than two layers; more shared memory than an H100 SM has."""
    hidden = check_hidden("mosaic_mlp", widths)
    if warpgroups not in (1, 2) or slots < 1:
        raise ValueError(f"mosaic_mlp runs 1 or 2 warpgroups and >= 1 slots; got "
                         f"warpgroups={warpgroups}, slots={slots}")
    need = smem_bytes(d_in, hidden[0], widths[-1], slots, warpgroups)
    if need > SMEM_LIMIT:
        raise ValueError(f"mosaic_mlp at d_in={d_in}, hidden={hidden[0]}, d_out={widths[-1]}, "
                         f"slots={slots}, warpgroups={warpgroups} needs {need} bytes of shared "
                         f"memory; an H100 SM has {SMEM_LIMIT}")


def mlp_layout(chains: int, rows: int, slots: int | None, warpgroups: int | None
               ) -> tuple[int, int]:
    """(warpgroups, slots) of a mosaic_mlp launch of `chains` MLPs on `rows` rows each: as
    given, else `pick_warpgroups`' and `MLP_SLOTS` (a 64-row program's MMA on a tile is half as
    long, so its ring is a slot deeper; it needs less shared memory than 2 warpgroups' 2 slots
    at any input width)."""
    wgs = warpgroups or pick_warpgroups(chains, rows, sm_count())
    return wgs, slots or MLP_SLOTS[wgs]


@functools.partial(jax.jit, static_argnames=("slots", "warpgroups", "approx_math", "narrow_out",
                                             "interpret"))
def mosaic_mlp(x: jax.Array, kernels: Sequence[jax.Array], biases: Sequence[jax.Array], *,
               slots: int | None = None, warpgroups: int | None = None,
               approx_math: bool = False, narrow_out: bool = False, interpret=None) -> jax.Array:
    """Mish MLP forward, x (..., in) -> (..., out) in f32 with bf16 operands, layers kernels[i]
    (a, b), biases[i] (b,): what `kernels.fused_mlp` computes at compute_dtype=bf16 (forward
    only, no VJP). `slots`: weight tiles in flight; `warpgroups`: 64-row warpgroups per
    program, sharing each weight tile; None picks both by the launch's size (`mlp_layout`; the
    same function whatever the layout: rows are independent). `approx_math`: the hidden
    layers' Mish as `mish_rsqrt` on approximate exp and rsqrt instructions (the same function to
    ~2^-22, below the bf16 rounding of each activation). `narrow_out`: only d_out (rounded up
    to 8) output columns go back to HBM, not the padded 64. `interpret`: None runs Pallas' GPU
    interpreter on CPU and the kernel elsewhere. Under jax.vmap the mapped weights (heads, seeds)
    become the kernel's MLP axis: one launch for all of them."""
    wgs = warpgroups or WARPGROUPS
    check_shapes(x.shape[-1], [k.shape[1] for k in kernels], slots or MLP_SLOTS[wgs], wgs)
    if interpret is None and jax.default_backend() == "cpu":
        from jax._src.pallas.mosaic_gpu.interpret.params import InterpretGPUParams
        interpret = InterpretGPUParams()
    lead = x.shape[:-1]
    grouped = _folding(slots, warpgroups, bool(approx_math), bool(narrow_out), interpret)
    out = grouped((x.reshape(1, -1, x.shape[-1]),),
                  ([k[None] for k in kernels], [b[None] for b in biases]))
    return out.reshape(*lead, -1)


@functools.cache
def _folding(slots: int | None, wgs: int | None, approx: bool, narrow: bool, interpret):
    return folding(lambda rows, w: _grouped(rows[0], *w, slots, wgs, approx, narrow, interpret))


def folding(inner):
    """grouped(rows, weights) = inner(rows, weights) for a kernel over G independent problems:
    rows a tuple of (G, R, ...) arrays, weights a pytree of (G, ...) arrays, the output
    (G, ..., R, d) with its rows second to last. Its vmap folds the mapped axis into G (any
    weights mapped) or into R (only rows mapped), at any depth: one launch however deep."""
    @jax.custom_batching.custom_vmap
    def grouped(rows, weights):
        return inner(rows, weights)

    @grouped.def_vmap
    def _rule(axis_size, in_batched, rows, weights):
        rb, wb = in_batched
        A = axis_size
        if not any(jax.tree.leaves(wb)):  # one set of weights (so rows are mapped): more rows
            def more(a, mapped):  # (A, G, R, ...) -> (G, A R, ...)
                a = a if mapped else jnp.broadcast_to(a, (A, *a.shape))
                a = jnp.moveaxis(a, 0, 1)
                return a.reshape(a.shape[0], A * a.shape[2], *a.shape[3:])
            out = grouped(tuple(more(a, m) for a, m in zip(rows, rb)), weights)
            out = out.reshape(*out.shape[:-2], A, out.shape[-2] // A, out.shape[-1])
            return jnp.moveaxis(out, -3, 0), True

        def fold(a, mapped):  # (A, G, ...) -> (A G, ...)
            a = a if mapped else jnp.broadcast_to(a, (A, *a.shape))
            return a.reshape(A * a.shape[1], *a.shape[2:])

        out = grouped(tuple(fold(a, m) for a, m in zip(rows, rb)),
                      jax.tree.map(fold, weights, wb))
        return out.reshape(A, out.shape[0] // A, *out.shape[1:]), True

    return grouped
