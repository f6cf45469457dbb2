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
from collections.abc import Sequence
from typing import Any

from esac_mjx import cli_flags, presets, resume, rundir
from esac_mjx.config import ESACConfig, without_retired
from esac_mjx.envs import default_episode_length, known_envs

DEFAULTS = {"env": "point_mass", "preset": "quick", "num_timesteps": 20_000, "num_envs": 4,
            "num_seeds": 1, "num_evals": 10, "num_eval_envs": 8}


def episode_length_of(args: argparse.Namespace) -> int:
    """--episode-length, else the env's default (100 on the embedded toy task, else 1000)."""
    if args.episode_length is not None:
        return args.episode_length
    return default_episode_length(args.env)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="esac-train", formatter_class=cli_flags.HelpFormatter, allow_abbrev=False,
        description="Train ESAC / SDAC / SAC on an MJX environment; with no flags, a short "
                    "CPU-friendly run of the 'quick' preset on the embedded point_mass task. The "
                    "method, its equations and each departure from the paper, with the config "
                    "field that controls it: docs/algorithm.md.")
    p.add_argument("--env", default=DEFAULTS["env"], help=f"environment, one of {known_envs()}")
    p.add_argument("--preset", default=DEFAULTS["preset"],
                   help=f"named config, one of {presets.names()}")
    p.add_argument("--config", default=None, metavar="FILE",
                   help="start a new run from a saved config.json (or the run directory holding "
                        "it): its env, preset, sizes, seeds and full config; flags given beside it "
                        "override its values (--preset: that preset with the saved run's own "
                        "overrides). Not a resume: it writes a new run directory")
    for name, what in (("num_timesteps", "env steps per seed"),
                       ("num_envs", "parallel envs per seed")):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=DEFAULTS[name], help=what)
    p.add_argument("--episode-length", type=int, default=None,
                   help="time limit (default: 100 on point_mass, 1000 on the Brax and Playground "
                        "envs)")
    p.add_argument("--num-seeds", type=int, default=DEFAULTS["num_seeds"],
                   help="seeds in one program")
    p.add_argument("--seed", type=int, default=0, help="first seed (seeds are seed..seed+n-1)")
    for name, what in (("num_evals", "epochs (one eval after each)"),
                       ("num_eval_envs", "eval episodes per seed")):
        p.add_argument("--" + name.replace("_", "-"), type=int, default=DEFAULTS[name], help=what)
    p.add_argument("--logdir", default=None,
                   help="run directory (default: runs/<env>-<preset>-<time>)")
    p.add_argument("--resume", default=None, metavar="RUN_DIR",
                   help="continue the run saved in RUN_DIR (only execution flags may change)")
    p.add_argument("--overwrite", action=argparse.BooleanOptionalAction, default=False,
                   help="delete what --logdir holds first (a new run refuses a non-empty one)")
    # Stored as no_checkpoint / no_render: the names config.json and the --resume rules use.
    p.add_argument("--checkpoint", dest="no_checkpoint", action=cli_flags.NegatedFlag,
                   default=False, help="write a checkpoint after each epoch (--resume needs one)")
    p.add_argument("--render", dest="no_render", action=cli_flags.NegatedFlag, default=False,
                   help="render a rollout of the final policy into the run directory at the end "
                        "(esac-render RUN_DIR does it later)")
    p.add_argument("--quiet", action=argparse.BooleanOptionalAction, default=False,
                   help="no per-epoch progress lines (the summary path is still printed)")
    cli_flags.add_wandb_flags(p)
    h = p.add_argument_group("multi-host (one process per host; see esac_mjx.hosts)")
    h.add_argument("--distributed", action=argparse.BooleanOptionalAction, default=False,
                   help="jax.distributed.initialize() with cluster auto-detection (SLURM, Open "
                        "MPI, TPU)")
    h.add_argument("--coordinator", default=None, help="HOST:PORT of process 0 (explicit launch)")
    h.add_argument("--num-processes", type=int, default=None,
                   help="processes in the run (explicit launch)")
    h.add_argument("--process-id", type=int, default=None,
                   help="this process's index (explicit launch)")
    cli_flags.add_config_fields(p)
    return p


def _versions() -> dict[str, str]:
    import importlib.metadata as md
    out = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax",
                "orbax-checkpoint"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "absent"
    return out


class UsageError(Exception):
    """A refused invocation: one line for the user, exit code 2, nothing written."""


def _distributed(args: argparse.Namespace) -> bool:
    """Whether jax.distributed starts (before which no jax backend may be touched)."""
    return bool(args.distributed or args.coordinator or args.num_processes
                or args.process_id is not None)


def _plan(args: argparse.Namespace, argv: Sequence[str]
          ) -> tuple[str, ESACConfig, dict, dict, dict]:
    """Everything checked before anything is written: (run dir, config, overrides, the saved
    config.json of a resumed run or {}, the flags changed on resume). UsageError if refused."""
    from esac_mjx.validation import check_backend, check_env_dims, check_train_args, needs_env_dims

    saved: dict[str, Any] = {}
    changed: dict[str, tuple[Any, Any]] = {}
    if args.resume and args.config:
        raise UsageError("--config starts a new run and --resume continues one: give one of them")
    try:
        cli_flags.check_wandb(args)
        from_file = (cli_flags.apply_config_file(args, resume.given_flags(build_parser(), argv))
                     if args.config else {})  # the saved run's values where argv gives none
    except ValueError as e:
        raise UsageError(str(e)) from None
    if args.resume:
        if args.overwrite:
            raise UsageError("--overwrite and --resume exclude each other (--overwrite deletes the "
                             "run that --resume continues)")
        if not os.path.isfile(os.path.join(args.resume, "config.json")):
            raise UsageError(f"--resume {args.resume!r} is not a run directory (no config.json "
                             "in it)")
        from esac_mjx.checkpoint import saved_steps
        if not saved_steps(args.resume):
            raise UsageError(f"--resume {args.resume!r} has no checkpoint yet (it stopped before "
                             "its first epoch finished, or ran with --no-checkpoint); start it "
                             f"again with --logdir {args.resume} --overwrite")
        try:
            with open(os.path.join(args.resume, "config.json")) as fh:
                saved = json.load(fh)
            saved["cli"], saved["config"], saved["overrides"]  # all three are needed
            saved["config"] = without_retired(dict(saved["config"]))
            saved["overrides"] = without_retired(dict(saved["overrides"]))
        except (OSError, ValueError, KeyError, TypeError):
            raise UsageError(f"--resume {args.resume!r}: its config.json is unreadable") from None
        try:
            changed = resume.resume_changes(args, resume.given_flags(build_parser(), argv), saved)
        except resume.ResumeError as e:
            raise UsageError(str(e)) from None
        for k, v in saved["cli"].items():
            setattr(args, k, v)
        for dest, (_, new) in changed.items():
            setattr(args, dest, new)
        overrides = {**saved["overrides"], **{d[4:]: n for d, (_, n) in changed.items()
                                               if d.startswith("cfg_")}}
        run_dir = args.resume
    else:
        overrides = {**from_file, **{k[4:]: v for k, v in vars(args).items()
                                     if k.startswith("cfg_") and v is not None}}
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        # ':' of playground:<Name> is not a portable file name
        run_dir = args.logdir or os.path.join(
            "runs", f"{args.env.replace(':', '_')}-{args.preset}-{stamp}")
        args.episode_length = episode_length_of(args)
    try:
        cfg = presets.get(args.preset, **overrides)
        check_train_args(environment=args.env, num_timesteps=args.num_timesteps,
                         num_envs=args.num_envs, episode_length=args.episode_length,
                         num_seeds=args.num_seeds, num_evals=args.num_evals,
                         num_eval_envs=args.num_eval_envs, config=cfg)
        if needs_env_dims(cfg):  # refused here, before the run directory is touched
            from esac_mjx import envs
            check_env_dims(cfg, *envs.env_dims(envs.make_env(args.env)))
        # a distributed run's make_train refuses it, once jax.distributed has started
        if (cfg.mosaic_sampling or cfg.fast_path == "on") and not _distributed(args):
            import jax

            from esac_mjx import fastpath
            fastpath.check(cfg, fastpath.is_hopper(jax.devices()[0]))
            check_backend(cfg, jax.default_backend())
        if not args.resume:
            rundir.check_new(run_dir, args.overwrite)
    except (ValueError, TypeError, rundir.RunDirError) as e:
        raise UsageError(str(e)) from None
    return run_dir, cfg, overrides, saved, changed


def main(argv: Sequence[str] | None = None) -> int:
    """esac-train. Exit codes: 0 done, 1 failed while running (a full disk, non-finite values,
    no readable checkpoint), 2 refused before anything ran (bad flags, a run directory that is
    in use or not empty, a --resume that would change the run), 130 interrupted."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = shlex.join(["esac-train", *argv])
    args = build_parser().parse_args(argv)
    try:
        run_dir, cfg, overrides, saved, changed = _plan(args, argv)
    except UsageError as e:
        print(f"esac-train: error: {e}", file=sys.stderr)
        return 2
    from esac_mjx import hosts

    if _distributed(args):
        try:
            hosts.initialize(args.coordinator, args.num_processes, args.process_id)
        except ValueError as e:
            print(f"esac-train: error: {e}", file=sys.stderr)
            return 2
    rundir.quiet_disk_noise()
    lock: list[Any] = []  # the run directory's lock, once held (process 0)
    try:
        return _run(args, command, run_dir, cfg, overrides, saved, changed, lock)
    finally:
        for held in lock:
            held.release()


def _run(args: argparse.Namespace, command: str, run_dir: str, cfg: ESACConfig, overrides: dict,
         saved: dict, changed: dict, lock: list[Any]) -> int:
    import jax

    from esac_mjx import checkpoint, hosts
    from esac_mjx.loop import train
    from esac_mjx.runlog import RunLog

    main_process = hosts.is_main()
    ckpt_dir = os.path.join(run_dir, "checkpoints")
    log = None
    try:
        if main_process:
            lock.append(rundir.open_run_dir(run_dir, not args.resume, args.overwrite))
            record = _config_record(args, cfg, overrides, saved, changed, command)
            rundir.write_json(os.path.join(run_dir, "config.json"), record)
            # Every process trains its share of the seeds; only process 0 writes logs and summary.
            notes = [("Changed on resume", resume.describe_changes(changed))] if args.resume else []
            log = RunLog(run_dir, num_seeds=args.num_seeds, seed=args.seed,
                         num_timesteps=args.num_timesteps, command=command, quiet=args.quiet,
                         resumed=bool(args.resume), notes=notes, wandb=cli_flags.wandb_init(args),
                         saved_metrics={
                             s: checkpoint.saved_metrics(ckpt_dir, s)
                             for s in checkpoint.saved_steps(run_dir)} if args.resume else None)
    except rundir.RunDirError as e:
        print(f"esac-train: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        return _disk_failure(rundir.disk_error(e) or e, run_dir)
    if not args.quiet and main_process:
        print(f"[esac-train] {args.env} / {args.preset}: {args.num_timesteps} steps x "
              f"{args.num_seeds} seed(s) on {jax.devices()[0].platform}; outputs in "
              f"{os.path.abspath(run_dir)}", flush=True)
    status, rc, disk = "finished", 0, None
    try:
        train(args.env, args.num_timesteps, config=cfg, num_envs=args.num_envs,
              episode_length=args.episode_length, num_seeds=args.num_seeds, seed=args.seed,
              num_evals=args.num_evals, num_eval_envs=args.num_eval_envs,
              progress_fn=log.log if log is not None else None,
              checkpoint_logdir=None if args.no_checkpoint else ckpt_dir,
              restore_checkpoint_path=ckpt_dir if args.resume else None, native_metrics=True)
        if log is not None and not log.reconciled:  # restored at the end: nothing re-ran
            log.reconcile(max(checkpoint.saved_steps(run_dir), default=0))
    except KeyboardInterrupt:
        status, rc = "interrupted", 130
    except Exception as e:
        disk = rundir.disk_error(e)
        if disk is None and not isinstance(e, (ValueError, FloatingPointError, MemoryError,
                                                 RuntimeError, OSError)):
            if log is not None:  # a bug: still leave a summary, then fail with its traceback
                log.finish(f"crashed: {type(e).__name__}: {e}")
            raise
        # ValueError: the trainer's refusal of its arguments or of the checkpoint to resume
        rc = 2 if isinstance(e, ValueError) and disk is None else 1
        status = f"stopped with an error: {type(e).__name__}: {e}"
        if disk is None:
            print(f"esac-train: error: {e}", file=sys.stderr)
    if log is None:
        return _disk_failure(disk, run_dir) if disk is not None else rc
    try:
        if args.resume:
            record["resumes"][-1]["status"] = status
            rundir.write_json(os.path.join(run_dir, "config.json"), record)
        summary = log.finish(status)
    except OSError as e:
        disk = disk or rundir.disk_error(e) or e
    if disk is not None:
        return _disk_failure(disk, run_dir)
    word = {0: "done", 1: "stopped by an error", 2: "refused", 130: "interrupted"}[rc]
    print(f"[esac-train] {word} in {time.time() - log.t0:.1f} s; "
          f"summary: {os.path.abspath(summary)}", flush=True)
    if rc == 0 and not args.no_render and not args.no_checkpoint:
        _render_rollout(run_dir)
    return rc


def _config_record(args: argparse.Namespace, cfg: ESACConfig, overrides: dict, saved: dict,
                   changed: dict, command: str) -> dict[str, Any]:
    """config.json: what this run is (a resumed run's, with what each resume changed)."""
    import jax

    now = datetime.datetime.now().isoformat()
    cli_args = {k: getattr(args, k) for k in cli_flags.CLI_RECORD}
    base = saved or {"command": command, "started": now}
    if args.config and not saved:
        base["from_config"] = os.path.abspath(args.config)
    resumes = list(saved.get("resumes", []))
    if saved:
        resumes.append({"command": command, "started": now, "device": str(jax.devices()[0]),
                        "changed": {resume.flag(d): [resume.plain(o), resume.plain(n)]
                                    for d, (o, n) in changed.items()},
                        "status": "running"})
    return {**base, "cli": cli_args, "overrides": overrides,
            "config": dataclasses.asdict(cfg), "versions": _versions(),
            "device": saved.get("device", str(jax.devices()[0])), "resumes": resumes}


def _disk_failure(err: OSError, run_dir: str) -> int:
    print(f"esac-train: error: {rundir.disk_failure(err, run_dir)}", file=sys.stderr)
    return 1


def _render_rollout(run_dir: str) -> None:
    """One episode of the final policy into RUN_DIR/rollout.* (video, GIF or Brax HTML). In a fresh
    process: MuJoCo chose its GL backend when training imported it, and esac-render must choose."""
    import subprocess
    run_dir = os.path.abspath(run_dir)
    p = subprocess.run([sys.executable, "-m", "esac_mjx.render", run_dir], capture_output=True,
                       text=True, cwd=run_dir)
    lines = [line for line in (p.stdout + p.stderr).splitlines()
             if line.startswith(("[esac-render]", "esac-render:"))]
    print(lines[-1] if lines else f"[esac-train] rendering the rollout failed (exit "
          f"{p.returncode}); try esac-render {run_dir}", flush=True)


# ---------------------------------------------------------------- esac-eval
def build_eval_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="esac-eval", formatter_class=cli_flags.HelpFormatter, allow_abbrev=False,
        description="Evaluate a run's saved policy (deterministic rule) on its environment.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="an esac-train run directory")
    p.add_argument("--episodes", type=int, default=10, help="episodes (run in parallel)")
    p.add_argument("--seed-index", type=int, default=0, help="which of the run's seeds (0-based)")
    p.add_argument("--step", type=int, default=None,
                   help="checkpoint step (epoch) (default: the latest)")
    p.add_argument("--episode-length", type=int, default=None,
                   help="time limit (default: the run's)")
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
    from esac_mjx.evaluation import episode_returns

    try:  # an unreadable checkpoint is skipped with one line (or, named by --step, refused)
        policy = load_policy(os.path.join(args.run_dir, "checkpoints"), step=args.step,
                             seed_index=args.seed_index,
                             report=lambda msg: print(f"[esac-eval] {msg}", flush=True))
    except RuntimeError as e:
        print(f"esac-eval: error: {e}", file=sys.stderr)
        return 1
    env = make_env(cli["env"])
    length = args.episode_length or cli["episode_length"]
    t0 = time.time()
    run = jax.jit(lambda key: episode_returns(policy, env, args.episodes, length, key))
    ret = np.asarray(run(jax.random.PRNGKey(args.seed)))
    step = policy.step
    print(f"[esac-eval] {cli['env']} / {cli['preset']}, seed {cli['seed'] + args.seed_index} "
          f"(index {args.seed_index}), checkpoint {step}: {args.episodes} episode(s) of <= "
          f"{length} steps, deterministic: return {ret.mean():.2f} ± {ret.std():.2f} "
          f"(min {ret.min():.2f}, max {ret.max():.2f}; {time.time() - t0:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
