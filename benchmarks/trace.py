"""A census of the GPU kernels a training epoch runs: how many per iteration, how long the GPU is
busy against the wall clock, and which kernels (by kind and by name) take the busy time.

python -m benchmarks.trace --env ant --setting paper --methods sac,esac_flow_tide_fastest --seeds 1

Why: at the paper protocol (5 envs) an iteration is hundreds of small kernels, and a lever helps
only where the time is. A busy fraction near 1 means the kernels themselves take the time (make
them faster or fewer FLOPs); far below 1, the GPU waits between kernels (launches, host syncs:
make them fewer). Each method compiles, runs two untimed epochs (throughput.measure_on: its
`iteration_ms` is the untraced rate), then one epoch under jax.profiler; the trace's GPU planes
give the kernels. Each row: kernels_per_iter, busy_ms_per_iter, traced_ms_per_iter,
busy_fraction, by_kind (count and ms per iteration of cuBLAS, XLA fusion, Triton, Mosaic, copy
and other kernels), by_part (the same by the trainer's part: each kernel's HLO op, which the
trace names, looked up in the compiled program, whose op names carry the trainer's
`jax.named_scope`s; PARTS) and the top kernels by busy time."""
from __future__ import annotations

import argparse
import contextlib
import glob
import re
import sys
import tempfile
import time
from typing import Any

import jax

from benchmarks.rows import emit_row, error_row
from benchmarks.throughput import METHODS, SETTINGS, measure_on, prepare
from esac_mjx import envs
from esac_mjx.provenance import device_name
from experiments.cli_args import add_flags

# Substrings of kernel names, first match wins: cuBLAS / cuBLASLt GEMMs, Pallas' Triton and
# Mosaic GPU kernels, XLA's own fusions, copies.
KINDS = (("cublas", ("gemm", "xmma", "cutlass", "cublas")), ("triton", ("triton",)),
         ("mosaic", ("mosaic",)), ("xla_fusion", ("fusion", "reduce", "loop_", "input_")),
         ("copy", ("memcpy", "memset", "copy")))


# The trainer's named scopes (train.py, agent.py, losses.py, actors/generative.py), the innermost
# one naming a kernel's part: the policy loss's candidate chains, its critic weights and its
# fitted forward and backward; the TD target's a' and Q'; the rest of each update step; acting's
# chains and its rule's scoring (TIDE's cross-head passes, the critics), the rest of acting; the
# env step; the replay's insert and sample.
PARTS = ("candidates", "weights", "fit", "target", "critic_step", "policy_step", "alpha_step",
         "act_chains", "act_score", "act", "env_step", "replay")
Event = tuple[float, float, str, str]  # start_ns, duration_ns, kernel name, its HLO op ("": none)


def kernel_kind(name: str) -> str:
    low = name.lower()
    return next((kind for kind, keys in KINDS if any(k in low for k in keys)), "other")


_INSTR = re.compile(r'^\s*(?:ROOT\s+)?%([\w.\-]+) = .*?[\w\-]+\((.*?)\)(?:, |$)')


def op_names(hlo_text: str) -> dict[str, str]:
    """Instruction name -> its op_name metadata, over a compiled module's text; each name also
    as a GPU kernel spells it ('.' as '_'). An instruction without one (a fusion some backend
    passes leave bare) takes its first operand's that has one, as the text defines operands
    first; XLA's own copies of loop-carried values keep none."""
    out: dict[str, str] = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if m is None:
            continue
        meta = re.search(r'op_name="([^"]*)"', line)
        op = meta.group(1) if meta else next(
            (out[o] for o in re.findall(r"%([\w.\-]+)", m.group(2)) if o in out), None)
        if op is not None:
            out[m.group(1)] = op
            out.setdefault(m.group(1).replace(".", "_"), op)
    return out


def part_of(op_name: str) -> str:
    """The innermost of PARTS among op_name's scopes (jax's transform wrappers such as
    vmap(jvp(fit)) taken off), or "other"."""
    for comp in reversed(op_name.split("/")):
        name = re.sub(r"^(?:[\w\-]+\()+", "", comp).rstrip(")")
        if name in PARTS:
            return name
    return "other"


def event_part(name: str, hlo_op: str, names: dict[str, str]) -> str:
    """A kernel's part by its HLO op (else its own name) in `names`; "unattributed" where the
    program has no such op (a kernel the trace does not tie to one)."""
    op = names.get(hlo_op) or names.get(name)
    return "unattributed" if op is None else part_of(op)


def gpu_events(space) -> list[Event]:
    """(start_ns, duration_ns, name, hlo_op) of every kernel on a GPU stream of a jax
    ProfileData."""
    return [(e.start_ns, e.duration_ns, e.name, dict(e.stats).get("hlo_op", ""))
            for plane in space.planes if plane.name.startswith("/device:GPU")
            for line in plane.lines if line.name.startswith("Stream") for e in line.events]


def busy_ns(events: list[Event]) -> float:
    """The union of the events' intervals (kernels on two streams at once count once)."""
    total, end = 0.0, float("-inf")
    for start, dur, *_ in sorted(events):
        lo, hi = max(start, end), start + dur
        if hi > lo:
            total += hi - lo
        end = max(end, hi)
    return total


def census(events: list[Event], iters: int, traced_s: float, top: int = 12,
           names: dict[str, str] | None = None) -> dict[str, Any]:
    """Per-iteration kernel counts and busy time of `events`, one traced epoch of `iters`
    iterations that took `traced_s` on the host clock; by part where `names` (op_names of the
    program) is given."""
    if not events:
        raise ValueError("no GPU kernels in the trace (a run without a GPU has none)")
    busy = busy_ns(events) / 1e6 / iters
    traced = 1e3 * traced_s / iters
    kinds: dict[str, list[float]] = {}
    kernels: dict[str, list[float]] = {}
    parts: dict[str, list[float]] = {}
    loose: dict[str, list[float]] = {}  # unattributed kernels by name and HLO op
    for _, dur, name, hlo_op in events:
        keyed = [(kinds, kernel_kind(name)), (kernels, name)]
        if names is not None:
            part = event_part(name, hlo_op, names)
            keyed.append((parts, part))
            if part == "unattributed":
                keyed.append((loose, f"{name[:80]} @ {hlo_op or '-'}"))
        for table, key in keyed:
            acc = table.setdefault(key, [0, 0.0])
            acc[0] += 1
            acc[1] += dur
    per = lambda acc: {"count_per_iter": acc[0] / iters, "ms_per_iter": acc[1] / 1e6 / iters}  # noqa: E731
    ranked = sorted(kernels.items(), key=lambda kv: -kv[1][1])[:top]
    row = {"kernels_per_iter": len(events) / iters, "busy_ms_per_iter": busy,
           "traced_ms_per_iter": traced, "busy_fraction": busy / traced,
           "kernel_us_mean": sum(e[1] for e in events) / len(events) / 1e3,
           "by_kind": {k: per(v) for k, v in sorted(kinds.items())},
           "top": [{"name": n[:120], **per(v)} for n, v in ranked]}
    if names is not None:
        row["by_part"] = {k: per(v) for k, v in sorted(parts.items(), key=lambda kv: -kv[1][1])}
        # what the trace could not tie to the program, kernel @ HLO op, to find why
        row["unattributed_top"] = [{"kernel_at_op": k, **per(v)} for k, v in
                                   sorted(loose.items(), key=lambda kv: -kv[1][1])[:top]]
    return row


@contextlib.contextmanager
def named_ops():
    """Within: the persistent compilation cache keys programs on their op names too (its default
    leaves them out), so a program cached before the trainer's scopes changed is not reused with
    the old names."""
    flag = "jax_compilation_cache_include_metadata_in_key"
    old = getattr(jax.config, flag)
    jax.config.update(flag, True)
    try:
        yield
    finally:
        jax.config.update(flag, old)


def program_text(p) -> str:
    """The compiled text of the program a Prepared trainer's next epoch runs (the jit's cache
    or the persistent one holds it: prepare compiled it)."""
    tr, ts = p.trainer, p.state
    return tr.program(ts).lower(ts, p.iters, tr.plan(ts, p.iters)).compile().as_text()


def traced_epoch(p, trace_dir: str) -> tuple[list[Event], float]:
    """One epoch of a Prepared trainer under jax.profiler: its GPU kernels and host seconds."""
    from jax.profiler import ProfileData

    jax.profiler.start_trace(trace_dir)
    t0 = time.perf_counter()
    ts, m = p.trainer.epoch(p.state, p.iters)
    jax.block_until_ready(m)
    dt = time.perf_counter() - t0
    jax.profiler.stop_trace()
    files = glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True)
    return [ev for f in files for ev in gpu_events(ProfileData.from_file(f))], dt


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    add_flags(p, env="ant", out="trace.jsonl")
    p.add_argument("--setting", default="paper", choices=sorted(SETTINGS))
    p.add_argument("--methods", default="sac,esac_flow_tide_fastest",
                   help=f"comma list of {list(METHODS)}")
    p.add_argument("--seeds", type=int, default=1, help="seeds in one program")
    p.add_argument("--iters", type=int, default=0, help="iterations an epoch (0: the setting's)")
    a = p.parse_args(argv)
    methods = a.methods.split(",")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        p.error(f"unknown method(s) {unknown}; known: {list(METHODS)}")
    if a.seeds < 1 or a.iters < 0:
        p.error(f"--seeds {a.seeds} / --iters {a.iters}: give seeds >= 1 and iters >= 0")
    setting = {**SETTINGS[a.setting], **({"iters": a.iters} if a.iters else {})}
    env = envs.make_env(a.env)
    base = {"env": a.env, "device": device_name(), "date": time.strftime("%Y-%m-%d"),
            "setting": a.setting, "num_seeds": a.seeds, "iters": setting["iters"]}
    for m in methods:
        row: dict[str, Any] = {**base, "method": m}
        try:
            with named_ops():  # by_part reads the compiled program's op names
                prep = prepare(env, *METHODS[m], setting, a.seeds)
            rates, prep = measure_on(prep)
            row["iteration_ms"] = rates["iteration_ms"]
            names = op_names(program_text(prep))
            with tempfile.TemporaryDirectory() as d:
                events, dt = traced_epoch(prep, d)
            row |= census(events, setting["iters"], dt, names=names)
        except Exception as e:  # the other methods still run; the row says what broke
            row |= error_row(e)
        emit_row(a.out, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
