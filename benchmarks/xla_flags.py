"""XLA GPU flag sets measured against the default flags, each in its own process (XLA reads
XLA_FLAGS once, at backend start-up), in one call so every ratio has its baseline beside it.

python -m benchmarks.xla_flags --env ant --setting paper --methods esac_flow_tide --out flags.jsonl
Each row: one method under one flag set, with `vs_default` = its env-steps/s over the default's."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from typing import Any

from benchmarks.rows import emit_row
from experiments.cli_args import add_flags

# Why each set might help the epoch scan: at the paper protocol (5 envs) an iteration is ~hundreds
# of small kernels, so launch latency rules; CUDA graphs over whole loop bodies (WHILE/CONDITIONAL
# command buffers) remove most launches. The latency-hiding scheduler overlaps independent work
# (env step vs critic step). Triton GEMMs may fuse the small per-head matmuls with their epilogues.
FLAG_SETS: dict[str, str] = {
    "default": "",
    "no_graphs": "--xla_gpu_enable_command_buffer=",
    "graph_loops": ("--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,"
                    "WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1"),
    "latency_hiding": "--xla_gpu_enable_latency_hiding_scheduler=true",
    "triton_gemm_any": "--xla_gpu_triton_gemm_any=true",
    "loop_double_buffering": "--xla_gpu_enable_while_loop_double_buffering=true",
}


def check_sets(names: list[str]) -> None:
    bad = [n for n in names if n not in FLAG_SETS]
    if bad:
        raise SystemExit(f"unknown flag set(s) {bad}; allowed: {sorted(FLAG_SETS)}")
    if "default" not in names:
        raise SystemExit("the flag sets must include 'default' (the baseline of every ratio)")


def run_set(name: str, argv: list[str], timeout: float) -> list[dict[str, Any]]:
    """benchmarks.throughput under one flag set; its rows, or one error row."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + FLAG_SETS[name]).strip()
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "rows.jsonl")
        try:
            p = subprocess.run([sys.executable, "-m", "benchmarks.throughput", *argv, "--out", out],
                               env=env, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return [{"flags": name, "error": f"timed out after {timeout:.0f}s"}]
        rows = [json.loads(line) for line in open(out)] if os.path.exists(out) else []
        if p.returncode != 0 or not rows:
            return rows + [{"flags": name, "error": (p.stderr or p.stdout)[-400:]}]
    return [{**r, "flags": name, "xla_flags": FLAG_SETS[name]} for r in rows]


def add_ratios(rows: list[dict[str, Any]], base: dict[tuple, float]) -> list[dict[str, Any]]:
    """`vs_default` on every row whose (setting, method) has a default-flags rate in `base`."""
    for r in rows:
        b = base.get((r.get("setting"), r.get("method")))
        if b and "env_steps_per_s" in r:
            r["vs_default"] = r["env_steps_per_s"] / b
    return rows


def throughput_argv(env: str, setting: str, methods: str, iters: int = 0) -> list[str]:
    """benchmarks.throughput's arguments for one flag set's run (no Brax: its rows are ours)."""
    argv = ["--env", env, "--settings", setting, "--methods", methods, "--no-brax"]
    return argv + (["--iters", str(iters)] if iters else [])


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    add_flags(p, env="ant", out="xla_flags.jsonl")
    p.add_argument("--setting", default="paper")
    p.add_argument("--methods", default="esac_flow_tide")
    p.add_argument("--sets", default=",".join(FLAG_SETS), help=f"comma list of {list(FLAG_SETS)}")
    p.add_argument("--timeout", type=float, default=240.0, help="seconds per flag set")
    p.add_argument("--iters", type=int, default=0,
                   help="iterations per timed epoch (0: the setting's own)")
    a = p.parse_args(argv)
    names = a.sets.split(",")
    check_sets(names)
    names = ["default"] + [n for n in names if n != "default"]  # the baseline first
    tp_argv = throughput_argv(a.env, a.setting, a.methods, a.iters)
    base: dict[tuple, float] = {}
    for n in names:  # rows are written as each set finishes, so a cut-short call keeps them
        rows = run_set(n, tp_argv, a.timeout)
        if n == "default":
            base = {(r.get("setting"), r.get("method")): r["env_steps_per_s"]
                    for r in rows if "env_steps_per_s" in r}
        for r in add_ratios(rows, base):
            emit_row(a.out, r)
    return 0


if __name__ == "__main__":
    sys.exit(main())
