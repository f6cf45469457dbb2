"""The speed levers at the paper protocol, each against the default measured in the same process.

python -m benchmarks.levers --env ant --seeds 1,5 --out levers.jsonl
python -m benchmarks.levers --variants default,hoist,hoist+bf16 --seeds 5
python -m benchmarks.levers --setting massive --seeds 1 --variants default,mosaic_approx

Every (variant, seed count) program compiles at once (rows.run_concurrently); then the matmul
ceilings are measured, then each program is timed alone, seed count by seed count, the default
first and once more at the end (`default_repeat`: the run-to-run drift the ratios carry). Each
row: iteration_ms (ms per vectorised step of training: at the paper protocol 5 envs and 1 update;
`--setting` takes throughput.SETTINGS' other sizes, e.g. massive's 4096 envs x 64 updates),
env-steps/s and `vs_default`, the default's iteration_ms at the same seed count over the row's."""
from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import jax

from benchmarks.rows import emit_row, error_row
from benchmarks.throughput import SETTINGS, Prepared, measure_on, prepare_all
from esac_mjx import envs
from esac_mjx.provenance import device_name
from experiments.cli_args import add_flags

# name -> config overrides; "a+b" on the command line merges a's and b's.
LEVERS: dict[str, dict[str, Any]] = {
    "default": {},
    # The plain XLA path whatever fast_path's default: the baseline of "the old default".
    "plain": {"fast_path": "off"},
    "hoist": {"hoist_first_layer": True},
    "bf16": {"precision": "bf16"},
    "bf16_act": {"precision": "bf16_act"},
    "unroll20": {"chain_unroll": 20},
    "fused_bf16": {"precision": "bf16", "fused_sampling": True},
    "mosaic": {"precision": "bf16", "fused_sampling": True, "fused_kernel": "mosaic"},
    "mosaic_approx": {"precision": "bf16", "fused_sampling": True,
                      "fused_kernel": "mosaic_approx"},
    "chain": {"fused_chain": True},  # with mosaic or mosaic_approx: chain+mosaic_approx
    "critic": {"fused_critic": True},  # with mosaic or mosaic_approx: critic+mosaic_approx
    # the Mosaic kernels' programs at 2 warpgroups whatever a launch's size (the old layout)
    "wg2": {"kernel_warpgroups": 2},
    # Mish's gradient as one formula of its input: one saved array a layer, not autodiff's six
    "mish_cf": {"mish_grad": "closed_form"},
    # updates from the replay before the iteration's env step, on a second GPU stream beside it
    # (XLA_FLAGS must hold validation.STREAM_FLAG); 'lagged' alone is the one-stream control
    "lagged": {"lagged_updates": True},
    "streams": {"lagged_updates": True, "update_stream": 1},
    # epochs past warm-up with their update schedule fixed at compile time (no conditionals)
    "static": {"static_schedule": True},
    # Adam over one flat vector a network: its moment updates one elementwise pass an update
    "flat": {"flat_optimizer": True},
}
DEFAULT_VARIANTS = "default,hoist,bf16,bf16_act,unroll20"


def overrides_of(variant: str) -> dict[str, Any]:
    """The merged overrides of 'a+b+...' (ValueError naming an unknown part)."""
    out: dict[str, Any] = {}
    for part in variant.split("+"):
        if part not in LEVERS:
            raise ValueError(f"variant part {part!r} is not a lever; allowed: {list(LEVERS)} "
                             "(joined with '+')")
        out.update(LEVERS[part])
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(p, env="ant", preset="esac_flow", out="levers.jsonl", compile_workers=5)
    p.add_argument("--seeds", default="1,5", help="comma list of seed counts in one program")
    p.add_argument("--variants", default=DEFAULT_VARIANTS,
                   help=f"comma list of {list(LEVERS)} or their '+' combinations; "
                   "'default' is always measured")
    p.add_argument("--setting", default="paper", choices=sorted(SETTINGS),
                   help="envs, updates per step and batch (throughput.SETTINGS)")
    p.add_argument("--iters", type=int, default=None,
                   help="iterations per timed epoch (default: 100 at the paper protocol, else the "
                   "setting's own)")
    a = p.parse_args(argv)
    if a.iters is None:
        a.iters = 100 if a.setting == "paper" else SETTINGS[a.setting]["iters"]
    variants = ["default"] + [v for v in a.variants.split(",") if v and v != "default"]
    try:
        overrides = {v: overrides_of(v) for v in variants}
    except ValueError as e:
        p.error(str(e))
    seeds = [x for x in a.seeds.split(",") if x]
    if not seeds or not all(x.isdigit() and int(x) >= 1 for x in seeds) or a.iters < 1:
        p.error(f"--seeds {a.seeds!r} and --iters {a.iters} must be integers >= 1")
    seeds = [int(x) for x in seeds]
    from benchmarks.profile import matmul_ceilings  # after the usage checks: imports jax work

    env = envs.make_env(a.env)
    device = device_name()

    def emit(row: dict[str, Any]) -> None:
        emit_row(a.out, {"env": a.env, "preset": a.preset, "device": device,
                         "date": time.strftime("%Y-%m-%d"), **row})

    setting = {**SETTINGS[a.setting], "iters": a.iters}
    specs = {(v, n): (env, a.preset, overrides[v], setting, n) for n in seeds for v in variants}
    done = prepare_all(specs, a.compile_workers)
    ceil = matmul_ceilings(8192 if jax.default_backend() != "cpu" else 1024)
    emit({"part": "matmul_ceiling_tflops", **ceil})
    for n in seeds:
        base = None
        for v in variants + ["default_repeat"]:
            key = ("default" if v == "default_repeat" else v, n)
            row, done[key] = _measure(done[key])
            if v == "default" and "iteration_ms" in row:
                base = row["iteration_ms"]
            if base and "iteration_ms" in row:
                row["vs_default"] = base / row["iteration_ms"]
            emit({"part": "iteration", "variant": v, "num_seeds": n, "setting": a.setting,
                  **overrides.get(v, {}),
                  "num_envs": setting["num_envs"], "updates_per_step": setting["updates_per_step"],
                  "compile_workers": a.compile_workers, **row})
    return 0


def _measure(p: Any) -> tuple[dict[str, Any], Any]:
    """(row, what to measure next time): measure_on's, or the error row it already is / that
    measuring raised (the others go on)."""
    if not isinstance(p, Prepared):
        return p, p
    try:
        return measure_on(p)
    except Exception as e:  # keep measuring the others; the row says what broke
        row = error_row(e)
        return row, row


if __name__ == "__main__":
    sys.exit(main())
