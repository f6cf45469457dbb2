"""The flow backbone's whole T-step Euler chain as one Hopper kernel (Pallas, Mosaic GPU backend).

Why: `kernels_mosaic.mosaic_mlp` runs one chain step per launch, so every step also pays XLA's
concatenation of [s, x, e(t)], its padding and bf16 cast, the padded f32 output's round trip
through HBM and the Euler update. Here a program keeps its rows' x in registers (f32) across all T
steps (one loop in the kernel): each step writes the bf16 operand tile [x | e(t)] to shared memory,
runs the MLP as `mosaic_mlp` does (weights streamed from L2 through a ring of shared-memory slots,
wgmma with f32 accumulation, both warpgroups reading each tile), and updates x <- x - v / T. Only
the TIDE points' (x, v) and the final x go back to HBM.

The first layer reads two tiles: the state s (loaded once) and [x | e(t)]. With `packed` (where
the state, action and time embedding fit one 64-column tile together, Ant: 27 + 8 + 16) it reads
one, [x | e(t) | s], rewritten each step: s rides in x's padding columns of the f32 registers,
which the Euler update leaves exact (v is zero there). That streams one weight tile a step
fewer, and measured 1.73x slower on an H200 (benchmarks/RESULTS.md), so it is not the default.
The policy's first-layer weights are reordered and split by rows to match (zero rows for the
padding). The per-step time embedding e(t) comes in as a (T, temb) table. The velocity's
padded columns are exact zeros (zero weights and biases), so x's padding (zeros, or s) stays as
it was and the operand tile is a sum of two arrays with disjoint columns. The same function as
T calls of `mosaic_mlp` with the Euler update in f32 between them, up to the order of the first
layer's f32 sums."""
from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

from esac_mjx.kernels import mish
from esac_mjx.kernels_mosaic import (
    ROWS,
    SMEM_LIMIT,
    TILE_K,
    WARPGROUPS,
    _columns,
    _pad8,
    _swizzled,
    check_hidden,
    folding,
    launch,
    mish_rsqrt,
    output_layer,
    pick_warpgroups,
    sm_count,
)

_DT = jnp.bfloat16
# The weight ring where not given: 2 slots, whose loop trips are one step of the split layout's
# 10 tiles (Ant). Rings with trips of several steps (the packed layout's 9 tiles through 2 or
# 4 slots) ran 1.73x and more slower on an H200, perhaps from the unrolled trip's code size.
CHAIN_SLOTS = 2


def smem_bytes(T: int, hidden: int, n_hidden: int, d_act: int, slots: int,
               warpgroups: int = WARPGROUPS, registers: bool = False, packed: bool = False
               ) -> int:
    """Shared memory of one program's buffers, barriers aside: the s tile (none `packed`) and
    the [x | e] tile, the hidden activations (none with `registers`), W_out, the ring, the
    biases and e(t) table, the x and v staging."""
    rows = ROWS * warpgroups
    h = 0 if registers else rows * hidden
    bf16 = 2 * ((1 if packed else 2) * rows * TILE_K + h + hidden * TILE_K
                + slots * TILE_K * hidden)
    f32 = 4 * (n_hidden * hidden + TILE_K + T * TILE_K + 2 * rows * _pad8(d_act))
    return bf16 + f32


def tiles_per_step(widths: Sequence[int], packed: bool = False) -> int:
    """Weight tiles a chain step streams (W_out stays resident): W0's one `packed` (else two: the
    s rows, the [x | e] rows), then hidden / 64 for each hidden-to-hidden layer."""
    return (1 if packed else 2) + (len(widths) - 2) * (widths[0] // TILE_K)


def packs(d_state: int, d_act: int, temb: int) -> bool:
    """Whether [x | e | s] fits the first layer's one 64-column tile."""
    return d_state + d_act + temb <= TILE_K


def steps_per_trip(n: int, slots: int) -> int:
    """Chain steps of one kernel loop trip: the fewest whose tiles (n a step) fill whole rounds
    of the `slots`, so every trip streams its tile j through slot j % slots."""
    return slots // math.gcd(n, slots)


def pick_slots(n: int, slots: int, T: int) -> int:
    """The most slots, at most `slots`, whose trip length divides the T steps."""
    return max(d for d in range(1, slots + 1) if T % steps_per_trip(n, d) == 0)


def check_dims(d_state: int, d_act: int, temb: int) -> None:
    """ValueError unless the state fits one 64-column tile and the action with the time
    embedding another (Ant: 27; 8 + 16)."""
    if d_state > TILE_K or d_act + temb > TILE_K:
        raise ValueError(f"fused_chain needs an observation of at most {TILE_K} numbers and "
                         f"action + time embedding of at most {TILE_K}; got obs {d_state}, "
                         f"action {d_act}, time_embed_dim {temb}")


def check_shapes(d_state: int, d_act: int, temb: int, widths: Sequence[int], T: int,
                 slots: int, warpgroups: int = WARPGROUPS, registers: bool = False,
                 packed: bool = False) -> None:
    """ValueError naming what the chain kernel cannot run."""
    hidden = check_hidden("mosaic_flow_chain", widths)
    if widths[-1] != d_act:
        raise ValueError(f"mosaic_flow_chain needs an output of d_act={d_act}; got {widths[-1]}")
    check_dims(d_state, d_act, temb)
    if packed and not packs(d_state, d_act, temb):
        raise ValueError(f"a packed first layer needs obs + action + time_embed_dim <= {TILE_K}; "
                         f"got {d_state} + {d_act} + {temb}")
    per_step = tiles_per_step(widths, packed)
    if warpgroups not in (1, 2) or slots < 1 or T % steps_per_trip(per_step, slots):
        raise ValueError(f"mosaic_flow_chain runs 1 or 2 warpgroups and a number of slots whose "
                         f"loop trip (steps until the {per_step} weight tiles of a step fill "
                         f"whole rounds of slots) divides T={T}; got warpgroups={warpgroups}, "
                         f"slots={slots}")
    need = smem_bytes(T, hidden[0], len(hidden), d_act, slots, warpgroups, registers, packed)
    if need > SMEM_LIMIT:
        raise ValueError(f"mosaic_flow_chain at hidden={hidden[0]}, T={T}, slots={slots}, "
                         f"warpgroups={warpgroups} needs {need} bytes of shared memory; an H100 SM "
                         f"has {SMEM_LIMIT}")


def chain_layout(chains: int, rows: int, dims: tuple[int, int, int], widths: Sequence[int],
                 T: int, slots: int | None, warpgroups: int | None, registers: bool,
                 packed: bool) -> tuple[int, int]:
    """(warpgroups, slots) of a launch of `chains` chains of `rows` rows: as given, else
    `pick_warpgroups`' and `CHAIN_SLOTS`, with the most slots whose trip divides T
    (`pick_slots`). ValueError (`check_shapes`) where the layout cannot run."""
    wgs = warpgroups or pick_warpgroups(chains, rows, sm_count())
    slots = pick_slots(tiles_per_step(widths, packed), slots or CHAIN_SLOTS, T)
    check_shapes(*dims, widths, T, slots, wgs, registers, packed)
    return wgs, slots


def _body(T: int, points: tuple[int, ...], slots: int, wgs: int, approx: bool,
          interpreted: bool, n_layers: int, registers: bool, packed: bool, stagger: bool,
          *refs):
    """One program: rows [r * 64 wgs, (r + 1) * 64 wgs) of chain g, all T steps."""
    refs = list(refs)
    if packed:  # s rides in x0's columns: no s input, no s tile
        refs.insert(0, None)
    s_g, x0_g, e_g = refs[:3]
    w_g = refs[3:3 + n_layers]
    w_out_g, b_g, b_out_g, out_g = refs[3 + n_layers:7 + n_layers]
    scratch = refs[7 + n_layers:]
    if packed:
        scratch.insert(0, None)
    if registers:  # no activation buffer: each layer's output stays the next one's operand
        scratch.insert(2, None)
    s_s, xe_s, h_s, w_out_s, b_s, b_out_s, e_s, ox_s, ov_s, full, empty, fixed = scratch
    g, r, wg = jax.lax.axis_index("g"), jax.lax.axis_index("r"), jax.lax.axis_index("wg")
    mine = pl.ds(wg * ROWS, ROWS)
    rows = pl.ds(r * ROWS * wgs, ROWS * wgs)

    @pl.when(wg == 0)
    def _start():  # one warpgroup issues every copy; both wait on the barriers
        if s_s is not None:
            plgpu.copy_gmem_to_smem(s_g.at[g, rows], s_s, fixed.at[0])
        plgpu.copy_gmem_to_smem(w_out_g.at[g], w_out_s, fixed.at[1])
        plgpu.copy_gmem_to_smem(b_g.at[g], b_s, fixed.at[2])
        plgpu.copy_gmem_to_smem(b_out_g.at[g], b_out_s, fixed.at[3])
        plgpu.copy_gmem_to_smem(e_g.at[g], e_s, fixed.at[4])

    def first_x(x0_s):  # x0 in f32 registers, through a buffer the ring then reuses
        @pl.when(wg == 0)
        def _load():
            plgpu.copy_gmem_to_smem(x0_g.at[g, rows], x0_s, fixed.at[5])

        plgpu.barrier_wait(fixed.at[5])
        if interpreted:
            return x0_s[mine]
        return plgpu.load(x0_s.at[mine], (), layout=plgpu.Layout.WGMMA)

    x = pl.run_scoped(first_x, plgpu.SMEM((ROWS * wgs, TILE_K), jnp.float32),
                      collective_axes="wg")
    for b in range(1 if s_s is None else 0, 5):
        plgpu.barrier_wait(fixed.at[b])
    hidden = w_out_s.shape[0]
    lag = fixed.at[6] if stagger else None
    pl.run_scoped(functools.partial(_steps, T, points, slots, approx, interpreted, w_g, out_g,
                                    s_s, xe_s, h_s, w_out_s, b_s, b_out_s, e_s, ox_s, ov_s, full,
                                    empty, g, r, wg, wgs, lag, x),
                  plgpu.SMEM((slots, TILE_K, hidden), _DT, transforms=_swizzled()),
                  collective_axes="wg")


def _steps(T, points, slots, approx, interpreted, w_g, out_g, s_s, xe_s, h_s, w_out_s, b_s,
           b_out_s, e_s, ox_s, ov_s, full, empty, g, r, wg, wgs, lag, x, ring) -> None:
    """The T Euler steps of one program's rows, from x (f32 registers, WGMMA layout, padded to
    64 columns), their weights streamed through `ring`. out_g's columns: the final x, then x and
    v at each TIDE point, d_o (d_act rounded up to 8) each. A layer's tiles are 64-row K slices
    summed into one accumulator, and Mish runs once all are in. Without h_s (None) a hidden
    layer's bf16 output stays in registers as the next wgmma's left operand (its WGMMA
    layout), its 64-column K slices read from there. With `lag` (a barrier) the second
    warpgroup starts once the first has run its first layer's MMAs, and refills the ring itself
    (it releases each tile last), so the first never waits on a refill and can run up to the
    ring's depth ahead: one warpgroup's Mish can overlap the other's MMAs."""
    mine = pl.ds(wg * ROWS, ROWS)
    row0 = r * ROWS * wgs + wg * ROWS
    hidden, d_o = w_out_s.shape[0], ox_s.shape[1]
    act = mish_rsqrt if approx else mish
    # one step's streamed tiles in order, (layer, K tile): W0's one [x | e | s] tile (or its s
    # rows and its [x | e] rows), then the hidden layers'; every step streams the same n tiles
    # again. A loop trip runs `per` steps, the fewest whose per n tiles fill whole rounds of
    # slots, so tile j of a trip goes through slot j % slots in every trip: one loop
    tiles = [(layer, k) for layer in range(len(w_g)) for k in range(w_g[layer].shape[1] // TILE_K)]
    n = len(tiles)
    per = steps_per_trip(n, slots)
    span, trips = per * n, T // per

    def issue(j: int) -> None:
        layer, k = tiles[j % n]
        plgpu.copy_gmem_to_smem(w_g[layer].at[g, pl.ds(k * TILE_K, TILE_K)], ring.at[j % slots],
                                full.at[j % slots])

    refiller = wgs - 1 if lag is not None else 0  # it waits on every slot's release

    def release(j: int, trip) -> None:
        """This warpgroup is done reading tile j of `trip`; once both are, its slot takes the
        tile `slots` later (in the next trip's sequence where j + slots >= span)."""
        plgpu.barrier_arrive(empty.at[j % slots])

        @pl.when((wg == refiller) & ((j + slots < span) | (trip < trips - 1)))
        def _refill():
            plgpu.barrier_wait(empty.at[j % slots])
            issue(j + slots)

    @pl.when(wg == 0)
    def _fill():
        for j in range(slots):
            issue(j)

    if lag is not None:
        @pl.when(wg == 1)
        def _late():
            plgpu.barrier_wait(lag)

    def stage(buf, value, col: int) -> None:
        plgpu.wait_smem_to_gmem(0)  # this buffer's last copy out has read it
        buf[mine] = value[:, :d_o]
        plgpu.commit_smem()
        plgpu.copy_smem_to_gmem(buf.at[mine], out_g.at[g, pl.ds(row0, ROWS), pl.ds(col, d_o)])

    def layer_acc(srcs, j0: int, trip):
        def run(acc):
            for k, a in enumerate(srcs):
                plgpu.barrier_wait(full.at[(j0 + k) % slots])
                plgpu.wgmma(acc, a, ring.at[(j0 + k) % slots])
                plgpu.wgmma_wait(0)
                release(j0 + k, trip)
            return acc[...]
        return pl.run_scoped(run, plgpu.ACC((ROWS, hidden), jnp.float32))

    def one_step(trip, q: int, x):
        step = trip * per + q
        e = _columns(e_s.at[step], interpreted)
        xe_s[mine] = (x + jax.lax.broadcast_in_dim(e, x.shape, [1])).astype(_DT)
        plgpu.commit_smem()  # the stores, before the tensor cores read them
        j, h = q * n, None
        for layer in range(len(w_g)):
            n_k = w_g[layer].shape[1] // TILE_K
            if layer == 0:
                srcs = [xe_s.at[mine, pl.ds(0, TILE_K)]]
                if s_s is not None:
                    srcs.insert(0, s_s.at[mine, pl.ds(0, TILE_K)])
            elif h_s is None:
                srcs = [h[:, k * TILE_K:(k + 1) * TILE_K] for k in range(n_k)]
            else:
                srcs = [h_s.at[mine, pl.ds(k * TILE_K, TILE_K)] for k in range(n_k)]
            acc = layer_acc(srcs, j, trip)
            if lag is not None and layer == 0:
                @pl.when((wg == 0) & (step == 0))
                def _lead():
                    plgpu.barrier_arrive(lag)
            j += n_k
            bias = _columns(b_s.at[layer], interpreted)
            h = act(acc + jax.lax.broadcast_in_dim(bias, acc.shape, [1])).astype(_DT)
            if h_s is not None:
                # only this warpgroup's rows: the other's may still be read by its own wgmma
                h_s[mine] = h
                plgpu.commit_smem()
        v = output_layer(h if h_s is None else h_s.at[mine], w_out_s, b_out_s, interpreted)
        for p, at in enumerate(points):
            @pl.when(step == at)
            def _point(p=p):
                stage(ox_s, x, (1 + 2 * p) * d_o)
                stage(ov_s, v, (2 + 2 * p) * d_o)
        return x - v / T

    def one_trip(trip, x):
        for q in range(per):
            x = one_step(trip, q, x)
        return x

    x = jax.lax.fori_loop(0, trips, one_trip, x)
    stage(ox_s, x, 0)
    plgpu.wait_smem_to_gmem(0)

    @pl.when(wg == refiller)
    def _drain():  # each slot's last reads (no refill waited for them), before the scope ends
        for slot in range(slots):
            plgpu.barrier_wait(empty.at[slot])


def _grouped(s, x0, e, kernels, biases, T: int, points: tuple[int, ...], slots: int | None,
             wgs: int | None, approx: bool, registers: bool, packed: bool, stagger: bool,
             interpret) -> jax.Array:
    """s (G, R, d_s), x0 (G, R, d_a), e (G, T, temb), kernels[i] (G, a, b) with W0's rows in
    the order [s, x, e], biases[i] (G, b) -> (G, R, (1 + 2 P) d_o) f32: the final x, then x and
    v at each of the P points. `packed`: one first-layer tile [x | e | s]."""
    G, R, d_s = s.shape
    d_a, temb = x0.shape[2], e.shape[2]
    wgs, slots = chain_layout(G, R, (d_s, d_a, temb), [k.shape[2] for k in kernels], T, slots,
                              wgs, registers, packed)
    hidden = kernels[0].shape[2]
    n_hidden = len(kernels) - 1
    block = ROWS * wgs
    Rp, d_o = -(-R // block) * block, _pad8(d_a)
    rows = lambda a, dt: jnp.pad(a, ((0, 0), (0, Rp - R), (0, TILE_K - a.shape[2]))  # noqa: E731
                                 ).astype(dt)
    w0 = kernels[0]
    if packed:  # W0's rows as [x, e, s]; s in x0's columns after e's
        w0_t = jnp.concatenate([w0[:, d_s:], w0[:, :d_s]], axis=1)
        ws = [jnp.pad(w0_t, ((0, 0), (0, TILE_K - d_s - d_a - temb), (0, 0))).astype(_DT)]
        x0 = jnp.concatenate([x0.astype(jnp.float32), jnp.zeros((G, R, temb), jnp.float32),
                              s.astype(jnp.float32)], axis=2)
    else:
        w0_s = jnp.pad(w0[:, :d_s], ((0, 0), (0, TILE_K - d_s), (0, 0)))
        w0_xe = jnp.pad(w0[:, d_s:], ((0, 0), (0, TILE_K - d_a - temb), (0, 0)))
        ws = [jnp.concatenate([w0_s, w0_xe], axis=1).astype(_DT)]
    ws += [k.astype(_DT) for k in kernels[1:-1]]
    w_out = jnp.pad(kernels[-1], ((0, 0), (0, 0), (0, TILE_K - d_a))).astype(_DT)
    b = jnp.stack([bb.astype(jnp.float32) for bb in biases[:-1]], axis=1)      # (G, L, H)
    b_out = jnp.pad(biases[-1].astype(jnp.float32), ((0, 0), (0, TILE_K - d_a)))[:, None]
    # e(t) in the [x | e] tile's columns, zero under x's
    e_cols = jnp.pad(e.astype(jnp.float32), ((0, 0), (0, 0), (d_a, TILE_K - d_a - temb)))
    sw = _swizzled()
    # The interpreter's wgmma takes shared-memory operands only: it runs the buffer layout.
    registers = registers and not interpret
    h_s = [] if registers else [plgpu.SMEM((block, hidden), _DT, transforms=sw)]
    s_s = [] if packed else [plgpu.SMEM((block, TILE_K), _DT, transforms=sw)]
    call = launch(
        functools.partial(_body, T, points, slots, wgs, approx, bool(interpret), n_hidden,
                          registers, packed, stagger and wgs > 1),
        out_type=jax.ShapeDtypeStruct((G, Rp, (1 + 2 * len(points)) * d_o), jnp.float32),
        scratch_types=[
            *s_s,                                                 # s (or in [x | e | s])
            plgpu.SMEM((block, TILE_K), _DT, transforms=sw),      # [x | e(t)] (| s)
            *h_s,                                                 # activations (or registers)
            plgpu.SMEM((hidden, TILE_K), _DT, transforms=sw),
            plgpu.SMEM((n_hidden, hidden), jnp.float32),
            plgpu.SMEM((1, TILE_K), jnp.float32),
            plgpu.SMEM((T, TILE_K), jnp.float32),
            plgpu.SMEM((block, d_o), jnp.float32),                # x out
            plgpu.SMEM((block, d_o), jnp.float32),                # v out
            plgpu.Barrier(num_barriers=slots),
            plgpu.Barrier(num_arrivals=wgs, num_barriers=slots),
            plgpu.Barrier(num_barriers=7),                        # copies in; the lag
        ],
        grid=(G, Rp // block), wgs=wgs, approx=approx, interpret=interpret, name="esac_chain")
    states = [] if packed else [rows(s, _DT)]
    return call(*states, rows(x0, jnp.float32), e_cols, *ws, w_out, b, b_out)[:, :R]


@functools.partial(jax.jit, static_argnames=("points", "slots", "warpgroups", "approx_math",
                                             "registers", "packed", "stagger", "interpret"))
def mosaic_flow_chain(s: jax.Array, x0: jax.Array, e: jax.Array, kernels: Sequence[jax.Array],
                      biases: Sequence[jax.Array], *, points: tuple[int, ...],
                      slots: int | None = None, warpgroups: int | None = None,
                      approx_math: bool = False,
                      registers: bool = False, packed: bool = False, stagger: bool = False,
                      interpret=None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The Euler chain x <- x - MLP([s, x, e_i]) / T for i = 0..T-1 from x0, forward only: s (...,
    d_s) and x0 (..., d_a) per row, e (T, temb) the time embedding of each step, the Mish MLP's
    layers kernels[i] (a, b) and biases[i] (b,) with bf16 operands and f32 accumulation (as
    `kernels_mosaic.mosaic_mlp`), the update in f32. `slots`: weight tiles in flight, at most;
    the most whose loop trip divides T is used (`pick_slots`). `warpgroups`: 64-row warpgroups a
    program; None picks both by the launch's size (`chain_layout`; the same function whatever
    the layout: rows are independent). The first layer reads two tiles, s and [x | e]; with
    `packed` one, [x | e | s] (ValueError where the three do not fit it: `packs`). `registers`:
    the hidden activations stay in registers as the next layer's wgmma operand instead of going
    through shared memory (the same function; a layout the sweep times; the interpreter, whose
    wgmma reads shared memory only, runs the buffer layout). `stagger`: with two warpgroups,
    the second starts a layer behind the first and refills the ring (`_steps`; the same
    function, a schedule the sweep times). Returns the final
    x (..., d_a), unclipped, and x and v at the steps `points` (call order), each (P, ..., d_a).
    Under jax.vmap the mapped weights (heads, seeds) become the kernel's chain axis: one
    launch."""
    T = e.shape[0]
    widths = [k.shape[1] for k in kernels]
    dims = (s.shape[-1], x0.shape[-1], e.shape[-1])
    check_shapes(*dims, widths, T, pick_slots(tiles_per_step(widths, packed),
                                              slots or CHAIN_SLOTS, T),
                 warpgroups or WARPGROUPS, registers, packed)
    if sorted(set(points)) != list(points) or not all(0 <= p < T for p in points):
        raise ValueError(f"points={points}: increasing step indices in [0, {T})")
    if interpret is None and jax.default_backend() == "cpu":
        from jax._src.pallas.mosaic_gpu.interpret.params import InterpretGPUParams
        interpret = InterpretGPUParams()
    lead, d_a = x0.shape[:-1], x0.shape[-1]
    s = jnp.broadcast_to(s, (*lead, s.shape[-1]))
    grouped = _folding(T, points, slots, warpgroups, bool(approx_math), bool(registers), packed,
                       bool(stagger), interpret)
    out = grouped((s.reshape(1, -1, s.shape[-1]), x0.reshape(1, -1, d_a)),
                  (e[None], [k[None] for k in kernels], [b[None] for b in biases]))
    d_o = _pad8(d_a)
    out = out[0].reshape(*lead, 1 + 2 * len(points), d_o)[..., :d_a]
    traj = jnp.moveaxis(out[..., 1:, :], -2, 0)
    return out[..., 0, :], traj[0::2], traj[1::2]


@functools.cache
def _folding(T, points, slots, wgs, approx, registers, packed, stagger, interpret):
    return folding(lambda rows, w: _grouped(*rows, *w, T, points, slots, wgs, approx, registers,
                                            packed, stagger, interpret))
