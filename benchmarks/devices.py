"""One seed sweep on one device and on every local device, in one process: wall time, env-steps/s,
the speed-up, and whether per-seed results are the same (they must be: seeds never interact).

python -m benchmarks.devices --env ant --preset esac_flow --num-seeds 8 --num-timesteps 20000 \
    --out devices.jsonl
Rows: one per device count (compile epoch timed apart from the steady epochs), then a comparison
row with the speed-up and the largest per-seed difference in eval return and critic loss."""
from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import jax
import numpy as np

from benchmarks.rows import emit_row
from esac_mjx import envs, presets
from esac_mjx.train import make_train, seed_keys
from experiments.cli_args import add_flags
from experiments.sweep import parse_override


def run_on(tr, devices: list, num_seeds: int, epochs: int, length: int) -> dict[str, Any]:
    ts = tr.init(seed_keys(0, num_seeds), devices=devices)
    t0 = time.perf_counter()
    ts, m = tr.epoch(ts, length)  # compile + first epoch
    jax.block_until_ready(m)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(epochs - 1):
        ts, m = tr.epoch(ts, length)
    jax.block_until_ready(m)
    steady = time.perf_counter() - t0
    ret = np.asarray(jax.device_get(tr.evaluate(ts, seed_keys(10_000, num_seeds))))
    steps = num_seeds * tr.num_envs * length * (epochs - 1)
    return {"num_devices": len(devices), "device_kind": str(devices[0].device_kind),
            "first_epoch_s": first, "steady_s": steady, "wall_s": first + steady,
            "env_steps_per_s": steps / steady if epochs > 1 else None,
            "eval_return": ret.reshape(num_seeds, -1).mean(-1).tolist(),
            "critic_loss": np.asarray(jax.device_get(m["critic_loss"]))
            .reshape(num_seeds, -1)[:, -1].tolist()}


def compare(one: dict[str, Any], all_: dict[str, Any], rtol: float) -> dict[str, Any]:
    diffs = {k: float(np.max(np.abs(np.subtract(one[k], all_[k]))))
             for k in ("eval_return", "critic_loss")}
    scale = max(1.0, float(np.max(np.abs(one["eval_return"]))))
    return {"speedup_wall": one["wall_s"] / all_["wall_s"],
            "speedup_steady": (all_["env_steps_per_s"] or 0) / (one["env_steps_per_s"] or 1),
            **{f"max_abs_diff_{k}": v for k, v in diffs.items()},
            "same_per_seed": diffs["eval_return"] <= rtol * scale}


def check_seeds(num_seeds: int, num_devices: int) -> None:
    if num_seeds % num_devices:
        raise SystemExit(f"--num-seeds {num_seeds} must be a multiple of the {num_devices} local "
                         "devices")


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    add_flags(p, env="ant", preset="esac_flow", num_seeds=8, num_timesteps=20_000, num_envs=5,
              episode_length=1000, override=[], out="devices.jsonl")
    p.add_argument("--epochs", type=int, default=4,
                   help="equal epochs; the first holds the compile")
    p.add_argument("--rtol", type=float, default=1e-4, help="tolerance of the per-seed comparison")
    a = p.parse_args(argv)
    devs = jax.local_devices()
    check_seeds(a.num_seeds, len(devs))
    cfg = presets.get(a.preset, **parse_override(" ".join(a.override)))
    length = a.num_timesteps // (a.num_envs * a.epochs)
    if length < 1:
        raise SystemExit(f"--num-timesteps {a.num_timesteps} is fewer than num_envs x epochs")
    tr = make_train(cfg, envs.make_env(a.env), num_envs=a.num_envs, episode_length=a.episode_length,
                    num_timesteps=a.num_timesteps, num_eval_envs=2)
    base = {"env": a.env, "preset": a.preset, "num_seeds": a.num_seeds, "num_envs": a.num_envs,
            "env_steps_per_seed": length * a.num_envs * a.epochs, "date": time.strftime("%Y-%m-%d")}

    def emit(row: dict[str, Any]) -> None:
        row = {**base, **row}
        emit_row(a.out, row)

    one = run_on(tr, devs[:1], a.num_seeds, a.epochs, length)
    emit(one)
    if len(devs) > 1:
        every = run_on(tr, devs, a.num_seeds, a.epochs, length)
        emit(every)
        emit({"comparison": f"1 vs {len(devs)} devices", **compare(one, every, a.rtol)})
    return 0


if __name__ == "__main__":
    sys.exit(main())
