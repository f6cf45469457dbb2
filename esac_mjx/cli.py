"""`esac-train` (every config field is a flag; writes a run directory: config.json, metrics.jsonl,
tb/, plots/, checkpoints/, summary.md) and `esac-eval` (evaluate a run's saved policy)."""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import platform
import shlex
import sys
import time
from typing import TYPE_CHECKING, Any, Callable, Sequence

from esac_mjx import presets
from esac_mjx.config import ESACConfig, field_docs
from esac_mjx.envs import default_episode_length, known_envs

if TYPE_CHECKING:  # for annotations only
    import jax

    from esac_mjx.envs import Env

DEFAULTS = {"env": "point_mass", "preset": "quick", "num_timesteps": 20_000, "num_envs": 4,
            "num_seeds": 1, "num_evals": 10, "num_eval_envs": 8}


def _parse_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.replace("x", ",").split(",") if x.strip())


def _parse_bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not a boolean (use true/false)")


def episode_length_of(args: argparse.Namespace) -> int:
    """--episode-length, else the env's default (100 on the embedded toy task, else 1000)."""
    return args.episode_length if args.episode_length is not None else default_episode_length(args.env)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="esac-train", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Train ESAC / SDAC / SAC on an MJX environment; with no flags, a short "
                    "CPU-friendly run of the 'quick' preset on the embedded point_mass task.")
    p.add_argument("--env", default=DEFAULTS["env"], help=f"environment, one of {known_envs()}")
    p.add_argument("--preset", default=DEFAULTS["preset"], help=f"named config, one of {presets.names()}")
    p.add_argument("--num-timesteps", type=int, default=DEFAULTS["num_timesteps"], help="env steps per seed")
    p.add_argument("--num-envs", type=int, default=DEFAULTS["num_envs"], help="parallel envs per seed")
    p.add_argument("--episode-length", type=int, default=None,
                   help="time limit (default: 100 on point_mass, 1000 on the Brax and Playground envs)")
    p.add_argument("--num-seeds", type=int, default=DEFAULTS["num_seeds"], help="seeds in one program")
    p.add_argument("--seed", type=int, default=0, help="first seed (seeds are seed..seed+n-1)")
    p.add_argument("--num-evals", type=int, default=DEFAULTS["num_evals"], help="epochs (one eval after each)")
    p.add_argument("--num-eval-envs", type=int, default=DEFAULTS["num_eval_envs"], help="eval episodes per seed")
    p.add_argument("--logdir", default=None, help="run directory (default runs/<env>-<preset>-<time>)")
    p.add_argument("--resume", default=None, metavar="RUN_DIR", help="continue the run saved in RUN_DIR")
    p.add_argument("--no-checkpoint", action="store_true", help="do not write checkpoints")
    p.add_argument("--no-render", action="store_true", help="do not render a rollout of the final "
                   "policy into the run directory at the end (esac-render RUN_DIR does it later)")
    p.add_argument("--quiet", action="store_true", help="no per-epoch progress lines (the summary path "
                   "is still printed)")
    h = p.add_argument_group("multi-host (one process per host; see esac_mjx.hosts)")
    h.add_argument("--distributed", action="store_true",
                   help="jax.distributed.initialize() with cluster auto-detection (SLURM, Open MPI, TPU)")
    h.add_argument("--coordinator", default=None, help="HOST:PORT of process 0 (explicit launch)")
    h.add_argument("--num-processes", type=int, default=None, help="processes in the run (explicit launch)")
    h.add_argument("--process-id", type=int, default=None, help="this process's index (explicit launch)")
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


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = shlex.join(["esac-train", *argv])
    args = build_parser().parse_args(argv)
    if args.resume:
        if not os.path.isfile(os.path.join(args.resume, "config.json")):
            print(f"esac-train: error: --resume {args.resume!r} is not a run directory "
                  "(no config.json in it)", file=sys.stderr)
            return 2
        from esac_mjx.checkpoint import saved_steps
        if not saved_steps(args.resume):
            print(f"esac-train: error: --resume {args.resume!r} has no checkpoint yet (it stopped before "
                  "its first epoch finished, or ran with --no-checkpoint); start it again without "
                  "--resume", file=sys.stderr)
            return 2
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
        # ':' of playground:<Name> is not a portable file name
        run_dir = args.logdir or os.path.join("runs", f"{args.env.replace(':', '_')}-{args.preset}-{stamp}")
        args.episode_length = episode_length_of(args)
    try:
        cfg = presets.get(args.preset, **overrides)
    except (ValueError, TypeError) as e:
        print(f"esac-train: error: {e}", file=sys.stderr)
        return 2
    import jax

    from esac_mjx import hosts
    from esac_mjx.runlog import RunLog
    from esac_mjx.train import train

    if args.distributed or args.coordinator or args.num_processes or args.process_id is not None:
        try:
            hosts.initialize(args.coordinator, args.num_processes, args.process_id)
        except ValueError as e:
            print(f"esac-train: error: {e}", file=sys.stderr)
            return 2
    main_process = hosts.is_main()
    os.makedirs(run_dir, exist_ok=True)
    cli_args = {k: getattr(args, k) for k in ("env", "preset", "num_timesteps", "num_envs",
                                              "episode_length", "num_seeds", "seed", "num_evals",
                                              "num_eval_envs", "no_checkpoint")}
    if not args.resume and main_process:
        with open(os.path.join(run_dir, "config.json"), "w") as fh:
            json.dump({"cli": cli_args, "overrides": overrides, "config": dataclasses.asdict(cfg),
                       "versions": _versions(), "device": str(jax.devices()[0]),
                       "started": datetime.datetime.now().isoformat(), "command": command}, fh, indent=1)
    # Every process trains its share of the seeds; only process 0 writes logs, plots and summary.
    log = RunLog(run_dir, num_seeds=args.num_seeds, seed=args.seed, num_timesteps=args.num_timesteps,
                 command=command, quiet=args.quiet, resumed=bool(args.resume)) if main_process else None
    if not args.quiet and main_process:
        print(f"[esac-train] {args.env} / {args.preset}: {args.num_timesteps} steps x {args.num_seeds} "
              f"seed(s) on {jax.devices()[0].platform}; outputs in {os.path.abspath(run_dir)}", flush=True)
    status, rc = "finished", 0
    try:
        train(args.env, args.num_timesteps, config=cfg, num_envs=args.num_envs,
              episode_length=args.episode_length, num_seeds=args.num_seeds, seed=args.seed,
              num_evals=args.num_evals, num_eval_envs=args.num_eval_envs,
              progress_fn=log.log if log is not None else None,
              checkpoint_logdir=None if args.no_checkpoint else os.path.join(run_dir, "checkpoints"),
              restore_checkpoint_path=os.path.join(run_dir, "checkpoints") if args.resume else None)
    except (ValueError, FloatingPointError, MemoryError) as e:
        print(f"esac-train: error: {e}", file=sys.stderr)
        status, rc = f"stopped with an error: {type(e).__name__}: {e}", 1
    except KeyboardInterrupt:
        status, rc = "interrupted", 130
    except BaseException as e:  # still leave a summary, then fail as before
        if log is not None:
            log.finish(f"crashed: {type(e).__name__}: {e}")
        raise
    if log is None:
        return rc
    summary = log.finish(status)
    word = {0: "done", 1: "stopped by an error", 130: "interrupted"}[rc]
    print(f"[esac-train] {word} in {time.time() - log.t0:.1f} s; "
          f"summary: {os.path.abspath(summary)}", flush=True)
    if rc == 0 and not args.no_render and not args.no_checkpoint:
        _render_rollout(run_dir)
    return rc


def _render_rollout(run_dir: str) -> None:
    """One episode of the final policy into RUN_DIR/rollout.* (video, GIF or Brax HTML). In a fresh
    process: MuJoCo chose its GL backend when training imported it, and esac-render must choose."""
    import subprocess
    run_dir = os.path.abspath(run_dir)
    p = subprocess.run([sys.executable, "-m", "esac_mjx.render", run_dir], capture_output=True,
                       text=True, cwd=run_dir)
    lines = [l for l in (p.stdout + p.stderr).splitlines() if l.startswith("[esac-render]")
             or l.startswith("esac-render:")]
    print(lines[-1] if lines else f"[esac-train] rendering the rollout failed (exit {p.returncode}); "
          f"try esac-render {run_dir}", flush=True)


# ---------------------------------------------------------------- esac-eval
def rollout_returns(policy: Callable, env: "Env", episodes: int, episode_length: int,
                    key: "jax.Array") -> "jax.Array":
    """Returns of `episodes` parallel episodes (jax.vmap over envs, one jitted lax.scan over at most
    `episode_length` steps; reward stops counting once an episode is done)."""
    import jax
    import jax.numpy as jnp

    @jax.jit
    def run(key):
        k_reset, k_run = jax.random.split(key)
        st = jax.vmap(env.reset)(jax.random.split(k_reset, episodes))

        def body(c, k):
            st, ret, alive = c
            st = jax.vmap(env.step)(st, policy(st.obs, k))
            return (st, ret + alive * st.reward, alive * (1.0 - st.done)), None

        init = (st, jnp.zeros(episodes), jnp.ones(episodes))
        (_, ret, _), _ = jax.lax.scan(body, init, jax.random.split(k_run, episode_length))
        return ret

    return run(key)


def build_eval_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="esac-eval", formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        description="Evaluate a run's saved policy (deterministic rule) on its environment.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="an esac-train run directory")
    p.add_argument("--episodes", type=int, default=10, help="episodes (run in parallel)")
    p.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds (0-based)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (epoch); default latest")
    p.add_argument("--episode-length", type=int, default=None, help="default: the run's")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the episodes' initial states")
    return p


def eval_main(argv: Sequence[str] | None = None) -> int:
    args = build_eval_parser().parse_args(argv)
    from esac_mjx.checkpoint import check_run_dir, load_policy

    try:
        cli, steps = check_run_dir(args.run_dir, args.seed_index, args.step)
    except ValueError as e:
        print(f"esac-eval: error: {e}", file=sys.stderr)
        return 2
    if args.episodes < 1:
        print(f"esac-eval: error: --episodes {args.episodes} must be >= 1", file=sys.stderr)
        return 2
    import jax
    import numpy as np

    from esac_mjx.envs import make_env

    policy = load_policy(os.path.join(args.run_dir, "checkpoints"), step=args.step,
                         seed_index=args.seed_index)
    env = make_env(cli["env"])
    length = args.episode_length or cli["episode_length"]
    t0 = time.time()
    ret = np.asarray(rollout_returns(policy, env, args.episodes, length, jax.random.PRNGKey(args.seed)))
    step = args.step if args.step is not None else steps[-1]
    print(f"[esac-eval] {cli['env']} / {cli['preset']}, seed {cli['seed'] + args.seed_index} "
          f"(index {args.seed_index}), checkpoint {step}: {args.episodes} episode(s) of <= {length} "
          f"steps, deterministic: return {ret.mean():.2f} ± {ret.std():.2f} "
          f"(min {ret.min():.2f}, max {ret.max():.2f}; {time.time() - t0:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
