"""`esac-train`: every config field is a flag; writes config.json and metrics.jsonl to a run dir."""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import sys
import time
from typing import Any, Sequence

from esac_mjx import presets
from esac_mjx.config import ESACConfig, field_docs
from esac_mjx.envs import known_envs

DEFAULTS = {"env": "point_mass", "preset": "quick", "num_timesteps": 20_000, "num_envs": 4,
            "episode_length": 100, "num_seeds": 1, "num_evals": 10, "num_eval_envs": 8}


def _parse_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.replace("x", ",").split(",") if x.strip())


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not a boolean (use true/false)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="esac-train", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Train ESAC / SDAC / SAC on an MJX environment; with no flags, a short "
                    "CPU-friendly run of the 'quick' preset on the embedded point_mass task.")
    p.add_argument("--env", default=DEFAULTS["env"], help=f"environment, one of {known_envs()}")
    p.add_argument("--preset", default=DEFAULTS["preset"], help=f"named config, one of {presets.names()}")
    p.add_argument("--num-timesteps", type=int, default=DEFAULTS["num_timesteps"], help="env steps per seed")
    p.add_argument("--num-envs", type=int, default=DEFAULTS["num_envs"], help="parallel envs per seed")
    p.add_argument("--episode-length", type=int, default=DEFAULTS["episode_length"], help="time limit")
    p.add_argument("--num-seeds", type=int, default=DEFAULTS["num_seeds"], help="seeds in one program")
    p.add_argument("--seed", type=int, default=0, help="first seed (seeds are seed..seed+n-1)")
    p.add_argument("--num-evals", type=int, default=DEFAULTS["num_evals"], help="epochs (one eval after each)")
    p.add_argument("--num-eval-envs", type=int, default=DEFAULTS["num_eval_envs"], help="eval episodes per seed")
    p.add_argument("--logdir", default=None, help="run directory (default runs/<env>-<preset>-<time>)")
    p.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue the run saved in RUN_DIR")
    p.add_argument("--no-checkpoint", action="store_true", help="do not write checkpoints")
    g = p.add_argument_group("config fields (override the preset)")
    docs = field_docs()
    for f in dataclasses.fields(ESACConfig):
        flag = "--" + f.name.replace("_", "-")
        d = f.default
        if isinstance(d, bool):
            typ: Any = _parse_bool
        elif isinstance(d, tuple):
            typ = _parse_tuple
        else:
            typ = type(d)
        g.add_argument(flag, dest="cfg_" + f.name, type=typ, default=None,
                       help=f"{docs[f.name]} (default: {d!r} or the preset's)")
    return p


def _versions() -> dict[str, str]:
    import importlib.metadata as md
    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax", "orbax-checkpoint"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "absent"
    return out


def _jsonable(v: Any) -> Any:
    import numpy as np
    a = np.asarray(v)
    if a.dtype.kind in "fiub":
        return a.tolist()
    return v if isinstance(v, (str, list, dict)) else str(v)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.resume:
        with open(os.path.join(args.resume, "config.json")) as fh:
            saved = json.load(fh)
        cli = saved["cli"]
        for k, v in cli.items():
            setattr(args, k, v)
        run_dir = args.resume
        overrides = saved["overrides"]
    else:
        overrides = {k[4:]: v for k, v in vars(args).items() if k.startswith("cfg_") and v is not None}
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = args.logdir or os.path.join("runs", f"{args.env}-{args.preset}-{stamp}")
    try:
        cfg = presets.get(args.preset, **overrides)
    except (ValueError, TypeError) as e:
        print(f"esac-train: error: {e}", file=sys.stderr)
        return 2
    import jax

    from esac_mjx.train import train

    os.makedirs(run_dir, exist_ok=True)
    cli_args = {k: getattr(args, k) for k in ("env", "preset", "num_timesteps", "num_envs",
                                              "episode_length", "num_seeds", "seed", "num_evals",
                                              "num_eval_envs", "no_checkpoint")}
    if not args.resume:
        with open(os.path.join(run_dir, "config.json"), "w") as fh:
            json.dump({"cli": cli_args, "overrides": overrides, "config": dataclasses.asdict(cfg),
                       "versions": _versions(), "device": str(jax.devices()[0]),
                       "started": datetime.datetime.now().isoformat()}, fh, indent=1)
    metrics_path = os.path.join(run_dir, "metrics.jsonl")
    print(f"[esac-train] {args.env} / {args.preset}: {args.num_timesteps} steps x {args.num_seeds} "
          f"seed(s) on {jax.devices()[0].platform}; outputs in {os.path.abspath(run_dir)}", flush=True)
    t0 = time.time()

    def progress(step: int, m: dict[str, Any]) -> None:
        with open(metrics_path, "a") as fh:
            for i in range(args.num_seeds):
                row = {"seed": args.seed + i}
                for k, v in m.items():
                    v = _jsonable(v)
                    row[k] = v[i] if isinstance(v, list) and len(v) == args.num_seeds else v
                fh.write(json.dumps(row) + "\n")
        ret = m["eval_return_mean"]
        print(f"[esac-train] step {step:>9d}/{args.num_timesteps}  eval return "
              f"{float(ret.mean()):9.2f} (min {float(ret.min()):.2f}, max {float(ret.max()):.2f})  "
              f"{m['env_steps_per_s']:8.0f} env-steps/s  {time.time() - t0:7.1f} s", flush=True)

    try:
        train(args.env, args.num_timesteps, config=cfg, num_envs=args.num_envs,
              episode_length=args.episode_length, num_seeds=args.num_seeds, seed=args.seed,
              num_evals=args.num_evals, num_eval_envs=args.num_eval_envs, progress_fn=progress,
              checkpoint_logdir=None if args.no_checkpoint else os.path.join(run_dir, "checkpoints"),
              restore_checkpoint_path=os.path.join(run_dir, "checkpoints") if args.resume else None)
    except (ValueError, FloatingPointError, MemoryError) as e:
        print(f"esac-train: error: {e}", file=sys.stderr)
        return 1
    print(f"[esac-train] done in {time.time() - t0:.1f} s; metrics: {os.path.abspath(metrics_path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
