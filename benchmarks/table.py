"""Markdown tables of benchmark JSONL rows (throughput.py, xla_flags.py, scaling.py), for
benchmarks/RESULTS.md.

python -m benchmarks.table throughput.jsonl [xla_flags.jsonl ...]
Ratios are taken only between rows of the same file, setting, device and date (one run)."""
from __future__ import annotations

import json
import sys
from typing import Any

COLUMNS = ("setting", "method", "flags", "num_envs", "env_steps_per_s", "updates_per_s",
           "iteration_ms", "first_epoch_s", "vs_default", "device", "date")


def read(path: str) -> list[dict[str, Any]]:
    with open(path) as fh:
        return [json.loads(x) for x in fh if x.strip()]


def with_baselines(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Adds vs_raw_mjx and vs_brax_sac: env-steps/s over that baseline's in the same run."""
    def run_of(r):
        return (r.get("setting"), r.get("device"), r.get("date"), r.get("flags"))
    base = {(run_of(r), r["method"]): r["env_steps_per_s"] for r in rows
            if r.get("method") in ("raw_mjx", "brax_sac") and "env_steps_per_s" in r}
    out = []
    for r in rows:
        r = dict(r)
        for b in ("raw_mjx", "brax_sac"):
            v = base.get((run_of(r), b))
            if v and "env_steps_per_s" in r and r.get("method") != b:
                r[f"vs_{b}"] = r["env_steps_per_s"] / v
        out.append(r)
    return out


def fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    return "" if v is None else str(v)


def markdown(rows: list[dict[str, Any]]) -> str:
    rows = with_baselines(rows)
    cols = [c for c in COLUMNS + ("vs_raw_mjx", "vs_brax_sac", "error")
            if any(c in r for r in rows)]
    lines = ["| " + " | ".join(cols) + " |", "|" + " --- |" * len(cols)]
    for r in rows:
        cells = [fmt(r.get(c)).replace("|", "/").replace("\n", " ")[:120] for c in cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# Performance target 1: the paper protocol's 1M env steps at 5 envs are 200k iterations.
PAPER_ITERATIONS = 1_000_000 // 5


def scaling_markdown(rows: list[dict[str, Any]]) -> str:
    """benchmarks/scaling.py rows: per size, env-steps/s over all seeds and per seed, the speed-up
    over the same axis's smallest size in the same run, and on the seed axis the paper protocol's
    wall time (200k iterations x the measured ms per iteration; compile and evaluation excluded)."""
    cols = ["axis", "num_seeds", "num_envs", "updates_per_step", "precision", "env_steps_per_s",
            "per_seed", "vs_smallest", "iteration_ms", "paper_protocol_min", "device", "date"]
    def run_of(r):
        return (r.get("axis"), r.get("precision", "default"), r.get("device"), r.get("date"))
    first: dict[tuple, float] = {}
    for r in rows:
        if "env_steps_per_s" in r and run_of(r) not in first:
            first[run_of(r)] = r["env_steps_per_s"]
    lines = ["| " + " | ".join(cols + ["error"]) + " |", "|" + " --- |" * (len(cols) + 1)]
    for r in rows:
        r = dict(r, precision=r.get("precision", "default"))
        if "env_steps_per_s" in r:
            r["per_seed"] = r["env_steps_per_s"] / r["num_seeds"]
            r["vs_smallest"] = r["env_steps_per_s"] / first[run_of(r)]
            if r.get("axis") == "seeds":
                r["paper_protocol_min"] = PAPER_ITERATIONS * r["iteration_ms"] / 60e3
        cells = [fmt(r.get(c)).replace("|", "/")[:120] for c in cols + ["error"]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    paths = sys.argv[1:] if argv is None else argv
    if not paths:
        raise SystemExit("usage: python -m benchmarks.table FILE.jsonl [FILE.jsonl ...]")
    for p in paths:
        rows = read(p)
        md = scaling_markdown(rows) if rows and all("axis" in r for r in rows) else markdown(rows)
        print(f"{p}:\n\n{md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
