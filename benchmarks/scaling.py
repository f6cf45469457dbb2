"""Throughput vs number of seeds (one program, one GPU) and vs num_envs.

python -m benchmarks.scaling --env ant --out scaling.jsonl"""
from __future__ import annotations

import argparse
import sys
import time

import jax

from benchmarks.rows import emit_row
from benchmarks.throughput import SETTINGS, ours_rate
from esac_mjx import envs


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="ant")
    p.add_argument("--preset", default="esac_flow")
    p.add_argument("--seeds", default="1,2,4,8,16,32")
    p.add_argument("--num-envs", default="5,64,256,1024,4096")
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--out", default="scaling.jsonl")
    a = p.parse_args(argv)
    env = envs.make_env(a.env)
    device = str(jax.devices()[0].device_kind)

    def emit(row):
        row = {"env": a.env, "preset": a.preset, "device": device, "date": time.strftime("%Y-%m-%d"), **row}
        emit_row(a.out, row)

    base = {**SETTINGS["paper"], "iters": a.iters}
    for n in [int(x) for x in a.seeds.split(",") if x]:
        try:
            emit({"axis": "seeds", "num_seeds": n, "num_envs": base["num_envs"],
                  **ours_rate(env, a.preset, {}, base, num_seeds=n)})
        except Exception as e:  # e.g. out of memory at the largest sizes: record and go on
            emit({"axis": "seeds", "num_seeds": n, "error": f"{type(e).__name__}: {e}"[:300]})
    for e_ in [int(x) for x in a.num_envs.split(",") if x]:
        s = {**base, "num_envs": e_, "updates_per_step": max(1, e_ // 64), "iters": max(5, a.iters * 5 // max(e_, 5))}
        try:
            emit({"axis": "num_envs", "num_seeds": 1, "num_envs": e_, "updates_per_step": s["updates_per_step"],
                  **ours_rate(env, a.preset, {}, s)})
        except Exception as e:
            emit({"axis": "num_envs", "num_envs": e_, "error": f"{type(e).__name__}: {e}"[:300]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
