"""A sampling-sized MLP chain, plain XLA vs the fused Pallas kernels, across kernel variants.

python -m benchmarks.kernel_sweep --out kernel_sweep.jsonl

The policy loss's candidate sampling calls the K stacked [256, 256, 256] Mish policy MLPs on
B x N_mc rows each, T times per update; this times a T-step chain of such calls (all heads,
vmapped as in `backbones.sample_heads`, each step's action fed back), beside the plain XLA path at
each precision and the matmul ceilings of the same process. A chain, not one lone call: XLA
compiled a lone call 2.5x slower per step than the same work inside training (H100, 2026-12-15),
which made the kernel look faster than it is there."""
from __future__ import annotations

import argparse
import functools
import re
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks.counts import mlp_flops
from benchmarks.profile import matmul_ceilings, timeit
from benchmarks.rows import emit_row, error_row
from esac_mjx import kernels, kernels_chain, kernels_mosaic, presets
from esac_mjx.networks import MLP
from esac_mjx.provenance import device_name


def chain(mlp, x: jax.Array, steps: int, d: int) -> jax.Array:
    """`steps` Euler steps a <- a + mlp([fixed part of x, a]) / steps from x's last d columns, the
    shape of a sampling chain; steps = 1: mlp(x) alone."""
    if steps == 1:
        return mlp(x)
    fixed = x[..., :-d]
    step = lambda act, _: (act + mlp(jnp.concatenate([fixed, act], axis=-1)) / steps, None)
    return jax.lax.scan(step, x[..., -d:], None, length=steps)[0]


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--rows", type=int, default=256 * 64, help="rows per head (default B x N_mc)")
    p.add_argument("--fan-in", type=int, default=27 + 8 + 16,
                   help="obs + action + time embedding (Ant)")
    p.add_argument("--out-dim", type=int, default=8)
    # defaults: the variants still open after the first H100 sweeps (32 / 256 rows and 4 warps lost)
    p.add_argument("--block-rows", default="128,64")
    p.add_argument("--col-tiles", default="64,0",
                   help="kernels.fused_mlp col_tile values (0: whole matrices)")
    p.add_argument("--num-warps", default="8", help="kernels.fused_mlp num_warps values")
    p.add_argument("--tile-loops", default="1,0",
                   help="kernels.fused_mlp tile_loop values (1: looped column tiles)")
    p.add_argument("--chain-steps", type=int, default=20,
                   help="T: time a T-step chain of calls (each step's action fed back, as in "
                        "sampling), which XLA compiles as it does inside training; 1: one lone "
                        "call (the first sweeps)")
    p.add_argument("--mosaic", default="2x2,2x2a,1x2,1x3",
                   help="kernels_mosaic.mosaic_mlp variants (bf16), warpgroups x slots, an 'a' "
                        "after it for approx_math (2x2a), an 'n' for narrow_out (2x2an); '' none")
    p.add_argument("--whole-chain", default="",
                   help="kernels_chain.mosaic_flow_chain variants, the whole T-step chain in one "
                        "launch: warpgroups x slots, an 'a' after it for approx_math (2x2a), an "
                        "'r' for the activations in registers (2x2ar), a 'p' for the packed "
                        "first layer, [x | e | s] in one tile (2x2ap), an 's' for the second "
                        "warpgroup staggered a layer behind (2x4ars); '' none")
    p.add_argument("--critic-fan-in", type=int, default=0,
                   help="also time one no-gradient critic read, 2K critics (esac_flow's "
                        "critic_hidden, one output) on --rows rows each with this fan-in (Ant: "
                        "27 + 8), XLA bf16 against each --mosaic variant (fused_critic's "
                        "launch and its GPU parity check); 0: none")
    p.add_argument("--out", default="kernel_sweep.jsonl")
    a = p.parse_args(argv)
    variants = {}
    for flag, text, parse in (("--mosaic", a.mosaic, _mosaic_variant),
                              ("--whole-chain", a.whole_chain, _chain_variant)):
        try:
            variants[flag] = [parse(v) for v in text.split(",")] if text else []
        except ValueError as e:
            p.error(f"{flag} {e}")
    mosaic, whole = variants["--mosaic"], variants["--whole-chain"]
    cfg = presets.get("esac_flow")
    K, hidden = cfg.num_heads, cfg.hidden
    flops = a.chain_steps * K * a.rows * mlp_flops(a.fan_in, hidden, a.out_dim)
    gpu = jax.default_backend() != "cpu"
    ceil = matmul_ceilings(8192 if gpu else 1024)
    device = device_name()

    def emit(row: dict[str, Any], dt: float | None = None, work: float = flops) -> None:
        if dt is not None:
            row |= {"ms": 1e3 * dt, "tflops_per_s": work / dt / 1e12}
        emit_row(a.out, {"device": device, "date": time.strftime("%Y-%m-%d"), "heads": K,
                         "rows_per_head": a.rows, "fan_in": a.fan_in, "hidden": list(hidden),
                         "chain_steps": a.chain_steps, **row})

    emit({"part": "matmul_ceiling_tflops", **ceil})
    x = jax.random.normal(jax.random.PRNGKey(0), (K, a.rows, a.fan_in))
    for prec in ("bf16", "tf32"):  # bf16 first: the rows that matter most if the call is cut
        net = MLP(hidden, a.out_dim, cfg.activation, prec)
        params = jax.vmap(lambda k: net.init(k, x[0]))(jax.random.split(jax.random.PRNGKey(1), K))
        plain = jax.jit(jax.vmap(lambda p_, x_: chain(lambda z: net.apply(p_, z), x_,
                                                      a.chain_steps, a.out_dim)))
        emit({"path": "xla", "precision": prec}, timeit(plain, params, x))
        ks, bs = kernels.mlp_layers(params["params"])
        for wgs, slots, approx, narrow in (mosaic if prec == "bf16" else []):
            hopper = jax.jit(jax.vmap(lambda x_, k_, b_: chain(lambda z: kernels_mosaic.mosaic_mlp(
                z, k_, b_, slots=slots, warpgroups=wgs, approx_math=approx, narrow_out=narrow),
                x_, a.chain_steps, a.out_dim)))
            _variant(emit, {"path": "mosaic", "precision": prec, "warpgroups": wgs,
                            "slots": slots, "approx_math": approx, "narrow_out": narrow}, hopper,
                     plain, params, (x, ks, bs), gpu)
        if prec == "bf16" and a.critic_fan_in > 0:
            _critic_reads(emit, cfg, a.rows, a.critic_fan_in, mosaic, gpu)
        first: list = []
        for wgs, slots, approx, registers, packed, stagger in (whole if prec == "bf16" else []):
            one = _whole_chain(a.out_dim, a.chain_steps, slots, wgs, approx, registers, packed,
                               stagger)
            _variant(emit, {"path": "mosaic_chain", "precision": prec, "warpgroups": wgs,
                            "slots": slots, "approx_math": approx,
                            **({"registers": True} if registers else {}),
                            **({"stagger": True} if stagger else {}),
                            "first_layer": "packed" if packed else "split"},
                     jax.jit(jax.vmap(one)),
                     plain, params, (x, ks, bs), gpu, first)
        cd = jnp.bfloat16 if prec == "bf16" else jnp.float32
        variants = [(int(b), int(c), int(w), bool(int(lp))) for w in a.num_warps.split(",")
                    for c in a.col_tiles.split(",") for lp in a.tile_loops.split(",")
                    # no tiles: nothing to loop
                    for b in a.block_rows.split(",") if int(c) or not int(lp)]
        for br, tile, nw, loop in variants:
            fused = jax.jit(jax.vmap(lambda x_, k_, b_: chain(lambda z: kernels.fused_mlp(
                z, k_, b_, block_rows=br, compute_dtype=cd, col_tile=tile, num_warps=nw,
                tile_loop=loop), x_, a.chain_steps, a.out_dim)))
            what = {"path": "pallas", "precision": prec, "block_rows": br, "col_tile": tile,
                    "num_warps": nw, "tile_loop": loop}
            _variant(emit, what, fused, plain, params, (x, ks, bs), gpu)
    return 0


def _parse_variant(text: str, flags: str, eg: str) -> tuple:
    """'2x3' -> (2 warpgroups, 3 slots, exact math, then False for each letter of `flags`); an
    'a' after it for approx_math, then each of `flags` that is set, in order."""
    m = re.fullmatch(r"(\d+)x(\d+)(a?)" + "".join(f"({f}?)" for f in flags), text.strip())
    if m is None:
        raise ValueError(f"{text!r}: give warpgroups x slots, e.g. {eg}")
    return (int(m[1]), int(m[2]), *(bool(g) for g in m.groups()[2:]))


def _mosaic_variant(text: str) -> tuple[int, int, bool, bool]:
    """mosaic_mlp's: (warpgroups, slots, approx_math, narrow_out), e.g. 2x2an."""
    return _parse_variant(text, "n", "2x2, 2x2a or 2x2an")


def _chain_variant(text: str) -> tuple[int, int, bool, bool, bool, bool]:
    """mosaic_flow_chain's: (warpgroups, slots, approx_math, registers, packed, stagger), e.g.
    2x4ars."""
    return _parse_variant(text, "rps", "2x2, 2x2a, 2x2ar, 2x2ap or 2x4ars")


def _whole_chain(d: int, steps: int, slots: int, wgs: int, approx: bool, registers: bool = False,
                 packed: bool = False, stagger: bool = False):
    """`chain` of mosaic_mlp calls as one kernels_chain launch: x's fixed columns are its state,
    no time embedding, and the output layer negated (its x - v / T is chain's a + mlp / T)."""
    def one(x, ks, bs):
        xT, _, _ = kernels_chain.mosaic_flow_chain(
            x[..., :-d], x[..., -d:], jnp.zeros((steps, 0)), [*ks[:-1], -ks[-1]],
            [*bs[:-1], -bs[-1]], points=(0,), slots=slots, warpgroups=wgs, approx_math=approx,
            registers=registers, packed=packed, stagger=stagger)
        return xT
    return one


def _critic_reads(emit, cfg, rows: int, fan_in: int, mosaic, gpu: bool) -> None:
    """One read of the policy loss's candidate weights: 2K critics, `rows` rows each, one output;
    XLA bf16 and each Mosaic variant (rows: path xla_critic / mosaic_critic, their TFLOP/s the
    read's own)."""
    C = 2 * cfg.num_heads
    net = MLP(cfg.critic_hidden, 1, cfg.activation, "bf16")
    x = jax.random.normal(jax.random.PRNGKey(2), (C, rows, fan_in))
    params = jax.vmap(lambda k: net.init(k, x[0]))(jax.random.split(jax.random.PRNGKey(3), C))
    plain = jax.jit(jax.vmap(net.apply))
    work = C * rows * mlp_flops(fan_in, cfg.critic_hidden, 1)
    critic_emit = functools.partial(emit, work=work)
    base = {"precision": "bf16", "critics": C, "critic_fan_in": fan_in,
            "critic_hidden": list(cfg.critic_hidden)}
    critic_emit({"path": "xla_critic", **base}, timeit(plain, params, x))
    ks, bs = kernels.mlp_layers(params["params"])
    for wgs, slots, approx, narrow in mosaic:
        read = jax.jit(jax.vmap(lambda x_, k_, b_: kernels_mosaic.mosaic_mlp(
            x_, k_, b_, slots=slots, warpgroups=wgs, approx_math=approx, narrow_out=narrow)))
        _variant(critic_emit, {"path": "mosaic_critic", **base, "warpgroups": wgs,
                               "slots": slots, "approx_math": approx, "narrow_out": narrow},
                 read, plain, params, (x, ks, bs), gpu)


def _variant(emit, what: dict[str, Any], fused, plain, params, args: tuple, gpu: bool,
             first: list | None = None) -> None:
    """One kernel variant's row: its time (on a GPU) and its largest difference from XLA's;
    with `first` (a list, empty until a variant runs) also whether its output equals, bit for
    bit, that of the first variant that ran (schedules of one function should)."""
    try:
        dt = timeit(fused, *args) if gpu else None
        out = fused(*args)
        err = float(jnp.abs(out - plain(params, args[0])).max())
        same = {}
        if first is not None:
            if first:
                same = {"bitwise_equal_first": bool(jnp.array_equal(out, first[0]))}
            else:
                first.append(out)
        emit(what | {"max_abs_diff": err} | same, dt)
    except Exception as e:  # a variant that cannot lower (block size, shared memory): says why
        emit(what | error_row(e))


if __name__ == "__main__":
    sys.exit(main())
