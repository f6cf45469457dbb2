"""The fused Pallas kernel compiled for an H100 (sm_90) on any machine, GPU or not: shared memory,
registers and register spills of every kernel variant.

pip install triton==3.5.1 && python -m benchmarks.triton_report --out triton_report.jsonl

Why: a program that needs more shared memory than an SM offers (232448 bytes on an H100) fails
at launch, and spilled registers cost local-memory traffic on every layer; both are fixed at
compile time, so they can be found without GPU time. The Triton IR is what jax's Pallas Triton
lowering emits when it cross-lowers for CUDA (`lowering_platforms=("cuda",)`); it is compiled
here by the pip `triton` package and its bundled ptxas, not by the Triton inside XLA / jaxlib
that compiles it on a GPU machine, so figures can differ by that version gap."""
from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks.rows import emit_row, error_row
from esac_mjx import kernels, presets

H100_SMEM_BYTES = 232448  # the most dynamic shared memory one program may use on sm_90


@contextlib.contextmanager
def _captured_modules() -> Iterator[list[str]]:
    from jax._src.pallas.triton import (
        lowering,  # private: the one place the Triton module exists as text
    )

    original, texts = lowering.lower_jaxpr_to_triton_module, []

    def grab(*args, **kwargs):
        result = original(*args, **kwargs)
        texts.append(result.module.operation.get_asm())
        return result

    lowering.lower_jaxpr_to_triton_module = grab
    try:
        yield texts
    finally:
        lowering.lower_jaxpr_to_triton_module = original


def triton_ir(fn: Callable[..., Any], *args: Any) -> list[str]:
    """The Triton IR (MLIR text) of every Pallas Triton kernel in `fn(*args)`, lowered for CUDA."""
    with _captured_modules() as texts:
        kernels.lower_for_cuda(jax.jit(fn), *args)
    if not texts:
        raise RuntimeError("no Triton kernel was lowered (a cached lowering, or no pallas_call in "
                           "fn)")
    return texts


def _ptxas() -> str:
    """TRITON_PTXAS_PATH, pip triton's bundled ptxas, pip's nvidia-cuda-nvcc one, or PATH's."""
    candidates = [os.environ.get("TRITON_PTXAS_PATH", "")]
    for pkg, sub in (("triton", ("backends", "nvidia", "bin")), ("nvidia.cuda_nvcc", ("bin",))):
        try:
            mod = importlib.import_module(pkg)
            candidates.append(os.path.join(os.path.dirname(mod.__file__ or list(mod.__path__)[0]),
                                           *sub, "ptxas"))
        except ImportError:
            pass
    candidates.append(shutil.which("ptxas") or "")
    for path in candidates:
        if path and os.path.exists(path):
            return path
    raise FileNotFoundError(f"no ptxas among {[c for c in candidates if c]}; set TRITON_PTXAS_PATH")


def _ptx_stats(ptx: str, arch: int) -> dict[str, int]:
    with tempfile.TemporaryDirectory() as d:
        src = os.path.join(d, "kernel.ptx")
        with open(src, "w") as fh:
            fh.write(ptx)
        info = subprocess.run([_ptxas(), "-v", f"--gpu-name=sm_{arch}a", src, "-o",
                               os.path.join(d, "k.cubin")],
                              capture_output=True, text=True, check=True).stderr
    grab = lambda pattern: int(m.group(1)) if (m := re.search(pattern, info)) else -1
    return {"registers": grab(r"Used (\d+) registers"),
            "spill_store_bytes": grab(r"(\d+) bytes spill stores"),
            "spill_load_bytes": grab(r"(\d+) bytes spill loads")}


def jaxlib_compile_stats(fn: Callable[..., Any], *args: Any) -> list[dict[str, int]]:
    """On a GPU machine whose jaxlib compiles Pallas' Triton kernels while lowering (jax >= 0.11):
    the shared memory jaxlib's own Triton gives each kernel in `fn(*args)`, and the PTX's
    registers / spills where a ptxas is found. The check of this report's pip-Triton figures."""
    from jax._src.lib import triton as lib_triton
    original, got = lib_triton.compile, []

    def record(platform, module, arch_name, **kw):
        result = original(platform, module, arch_name, **kw)
        got.append((result, int(arch_name.replace(".", ""))))
        return result

    lib_triton.compile = record
    try:
        jax.jit(fn).trace(*args).lower()
    finally:
        lib_triton.compile = original
    if not got:
        raise RuntimeError("jaxlib compiled no Triton kernel while lowering (it does from jaxlib "
                           "0.10.3 on a GPU machine; elsewhere use the pip-Triton report)")
    out = []
    for result, arch in got:
        row = {"smem_bytes": int(result.smem_bytes)}
        try:
            row |= _ptx_stats(result.asm, arch)
        except (FileNotFoundError, subprocess.CalledProcessError) as e:
            row["ptxas"] = str(e)[:200]
        out.append(row)
    return out


def compile_stats(ir_text: str, num_warps: int, num_stages: int = 3,
                  arch: int = 90) -> dict[str, int]:
    """Compile one Triton IR module for sm_`arch` (num_stages 3: Pallas' default on CUDA): shared
    memory, registers and spill bytes."""
    import triton
    from triton.backends.compiler import GPUTarget

    with tempfile.TemporaryDirectory() as d:
        src = os.path.join(d, "kernel.ttir")
        with open(src, "w") as fh:
            fh.write(ir_text)
        compiled = triton.compile(src, target=GPUTarget("cuda", arch, 32),
                                  options={"num_warps": num_warps, "num_stages": num_stages})
    return {"smem_bytes": int(compiled.metadata.shared), **_ptx_stats(compiled.asm["ptx"], arch)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--rows", type=int, default=4096,
                   help="rows of the call (only the grid depends on it)")
    p.add_argument("--fan-in", type=int, default=27 + 8 + 16,
                   help="obs + action + time embedding (Ant)")
    p.add_argument("--out-dim", type=int, default=8)
    p.add_argument("--block-rows", default="16,32,64,128,256")
    p.add_argument("--col-tiles", default="64,0")
    p.add_argument("--num-warps", default="4,8")
    p.add_argument("--tile-loops", default="0,1", help="kernels.fused_mlp tile_loop values")
    p.add_argument("--jaxlib", action="store_true",
                   help="on a GPU machine: jaxlib's own Triton compiles each variant (no pip "
                        "triton needed)")
    p.add_argument("--out", default="triton_report.jsonl")
    a = p.parse_args(argv)
    hidden = presets.get("esac_flow").hidden
    dims = [a.fan_in, *hidden, a.out_dim]
    ks = [jnp.zeros((i, o)) for i, o in zip(dims[:-1], dims[1:])]
    bs = [jnp.zeros((o,)) for o in dims[1:]]
    x = jnp.zeros((a.rows, a.fan_in))
    if a.jaxlib:
        compiler = f"{jax.devices()[0].device_kind}, compiled by jaxlib {jax.__version__}'s Triton"
    else:
        import triton
        compiler = (f"{jax.devices()[0].platform.upper()}, compiled for sm_90 by triton "
                    f"{triton.__version__}")
    base = {"device": compiler, "date": time.strftime("%Y-%m-%d"), "dims": dims,
            "smem_limit_bytes": H100_SMEM_BYTES}
    for prec, cd in (("bf16", jnp.bfloat16), ("tf32", jnp.float32)):
        for tile, loop in ((c, bool(lp)) for c in map(int, a.col_tiles.split(","))
                           for lp in map(int, a.tile_loops.split(",")) if c or not lp):
            stages = kernels.pipeline_stages(cd, loop)
            for br in map(int, a.block_rows.split(",")):
                row = base | {"precision": prec, "col_tile": tile, "tile_loop": loop,
                              "num_stages": stages, "block_rows": br}
                kernel = lambda nw, br=br, cd=cd, tile=tile, loop=loop: (
                    lambda x_: kernels.fused_mlp(x_, ks, bs, block_rows=br, compute_dtype=cd,
                                                 col_tile=tile, tile_loop=loop, num_warps=nw,
                                                 interpret=False))
                if a.jaxlib:
                    stats_of = lambda nw, kernel=kernel: jaxlib_compile_stats(kernel(nw), x)[0]
                else:
                    try:
                        (ir,) = triton_ir(kernel(8), x)  # the IR does not depend on num_warps
                    except Exception as e:
                        emit_row(a.out, row | error_row(e))
                        continue
                    stats_of = lambda nw, ir=ir, stages=stages: {"dots": ir.count("tt.dot"),
                                                                 **compile_stats(ir, nw, stages)}
                for nw in map(int, a.num_warps.split(",")):
                    try:
                        stats = stats_of(nw)
                        emit_row(a.out, row | {"num_warps": nw, **stats,
                                               "fits_smem": stats["smem_bytes"] <= H100_SMEM_BYTES})
                    except Exception as e:
                        emit_row(a.out, row | {"num_warps": nw, **error_row(e)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
