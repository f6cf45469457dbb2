"""Throughput vs number of seeds (one program, one GPU) and vs num_envs.

python -m benchmarks.scaling --env ant --out scaling.jsonl
# performance target 1:
python -m benchmarks.scaling --env ant --seeds 5 --num-envs "" --precision tf32,bf16

The seed axis runs at the paper protocol (5 envs, 1 update per step), so its 5-seed rows give
performance target 1's time: 200k iterations x the measured ms per iteration."""
from __future__ import annotations

import argparse
import sys
import time

from benchmarks.rows import emit_row
from benchmarks.throughput import SETTINGS, measure_or_error, prepare_all
from esac_mjx import envs
from esac_mjx.provenance import device_name
from experiments.cli_args import add_flags


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    add_flags(p, env="ant", preset="esac_flow", out="scaling.jsonl", compile_workers=4)
    p.add_argument("--seeds", default="1,2,4,8,16,32")
    p.add_argument("--num-envs", default="5,64,256,1024,4096")
    p.add_argument("--precision", default="", help="comma list of config precisions for the seed "
                   "axis (default: the preset's own); each is its own row per seed count. 'bf16@5' "
                   "is bf16 at 5 seeds only, 'default' the preset's own precision")
    p.add_argument("--iters", type=int, default=50)
    a = p.parse_args(argv)
    env = envs.make_env(a.env)
    device = device_name()

    def emit(row):
        row = {"env": a.env, "preset": a.preset, "device": device,
               "date": time.strftime("%Y-%m-%d"), **row}
        emit_row(a.out, row)

    base = {**SETTINGS["paper"], "iters": a.iters}
    specs, rows = {}, {}
    seed_counts = [int(x) for x in a.seeds.split(",") if x]
    for item in [x for x in a.precision.split(",") if x] or ["default"]:
        prec, _, only = item.partition("@")
        prec = None if prec == "default" else prec
        over = {} if prec is None else {"precision": prec}
        for n in [int(only)] if only else seed_counts:
            key = f"seeds{n}" + (f"_{prec}" if prec else "")
            specs[key] = (env, a.preset, over, base, n)
            rows[key] = {"axis": "seeds", "num_seeds": n, "num_envs": base["num_envs"], **over}
    for e_ in [int(x) for x in a.num_envs.split(",") if x]:
        s = {**base, "num_envs": e_, "updates_per_step": max(1, e_ // 64),
             "iters": max(5, a.iters * 5 // max(e_, 5))}
        specs[f"envs{e_}"] = (env, a.preset, {}, s, 1)
        rows[f"envs{e_}"] = {"axis": "num_envs", "num_seeds": 1, "num_envs": e_,
                             "updates_per_step": s["updates_per_step"]}
    # Every size compiles at once (threads), then each is timed alone; an error (e.g. out of
    # memory at the largest sizes) is that size's row and the others go on.
    done = prepare_all(specs, a.compile_workers)
    for k, row in rows.items():
        emit({**row, "compile_workers": a.compile_workers, **measure_or_error(done.pop(k))})
    return 0


if __name__ == "__main__":
    sys.exit(main())
