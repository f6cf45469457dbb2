r"""Named benchmark and experiment recipes for one time-limited job on a GPU machine.

    python -m benchmarks.recipes NAME OUTDIR SECONDS [KEY=VALUE ...]
    python -m benchmarks.recipes --list

A recipe is a list of steps, each a `python -m MODULE ARGS` with a share of the time budget:
a step may use `share` of the seconds left when it starts (less 10 s kept for the end), so a
slow or broken step leaves the later ones their time. Steps marked `concurrent` start together
and are waited for as a group. Every step's console output, less the import and deprecation
warnings, goes to OUTDIR/<log>; `device.txt` records the GPU and the package versions.

KEY=VALUE sets one of the recipe's parameters (listed by --list): e.g. `steps=40000 evals=16`
for `experiments`. An unknown recipe, parameter or a SECONDS that is not a positive integer
exits with status 2 before anything runs or is written.

`experiments` is resumable: its runs live in the git-ignored `runs/exp` (the machine's own disk)
with a persistent compile cache beside them, and the same command again continues every run from
its last finished epoch, so a long campaign runs as back-to-back jobs of a few minutes each.
"""
from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence

END_RESERVE_S = 10                     # kept back from every step for the runner's own end
NOISE = re.compile(r"warp|warning|warn\(", re.IGNORECASE)   # lines left out of the logs
RUNS = "runs"                          # git-ignored, so kept on the machine between jobs
CACHE_ENV = {"JAX_COMPILATION_CACHE_DIR": os.path.join(RUNS, "jax_cache"),
             "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1"}


@dataclasses.dataclass(frozen=True)
class Step:
    """`python -m module ARGS` with at most `share` of the seconds left when it starts.

    args is one shell-like string, split into words before the `{out}` (OUTDIR) and `{param}`
    placeholders are filled in, so a value with spaces stays one argument. `stop_signal` ends it
    at its limit (SIGINT lets a training CLI write its summary and keep its last checkpoint),
    SIGKILL follows `grace_s` later. `reserve_s` is kept for what follows, before the share."""
    module: str
    args: str
    share: float = 1.0
    log: str = ""
    concurrent: bool = False
    env: tuple[tuple[str, str], ...] = ()
    stop_signal: int = signal.SIGTERM
    grace_s: int = 20
    reserve_s: int = 0

    def argv(self, values: dict[str, str]) -> list[str]:
        return [word.format(**values) for word in shlex.split(self.args)]


@dataclasses.dataclass(frozen=True)
class Recipe:
    doc: str
    steps: tuple[Step, ...]
    params: tuple[tuple[str, str], ...] = ()
    finish: Callable[[str, dict[str, str]], None] | None = None  # (outdir, values), at the end


def _tp(settings: str, methods: str, share: float, log: str, extra: str = "") -> Step:
    return Step("benchmarks.throughput", f"--env ant --settings {settings} --methods {methods} "
                f"{extra} --out {{out}}/throughput.jsonl", share, log)


CORE = "sac,sdac,esac_flow_tide,esac_flow_best_of_n"
PARALLEL = "sac,sac_fresh_reset,sdac,esac_flow_tide,esac_flow_best_of_n,esac_flow_tide_bf16"
MASSIVE = "esac_flow_tide,esac_flow_tide_bf16,esac_flow_tide_fused_bf16"
PAPER_LEVERS = ("esac_flow_tide,esac_flow_tide_bf16,esac_flow_tide_bf16_act,"
                "esac_flow_tide_fused_bf16,esac_flow_tide_unrolled")
# 20 envs x 4 updates per vectorised step keep the paper's 1 update per 5 env steps with a
# quarter of its sequential acting steps; short epochs: a run stopped by the limit keeps its curve.
LEARN = Step("esac_mjx.cli", "--env ant --preset esac_flow --num-timesteps 1000000 --num-seeds 3 "
             "--num-envs 20 --updates-per-step 4 --num-evals 200 --num-eval-envs 5 --no-checkpoint "
             "--no-render --logdir {out}/ant_esac_flow", log="learn.log", stop_signal=signal.SIGINT)
KERNEL_SWEEP = "--out {out}/kernel_sweep.jsonl"


def _drop_tensorboard(out: str, values: dict[str, str]) -> None:
    shutil.rmtree(os.path.join(out, "ant_esac_flow", "tb"), ignore_errors=True)


EXP = os.path.join(RUNS, "exp")
EXP_MEM_FRACTION = "0.15"  # six JAX processes share one GPU, each allowed this much of its memory
EXP_COMMON = ("--num-timesteps {steps} --num-seeds 3 --num-envs 20 --num-evals {evals} "
              "--override updates_per_step=4 --override {override}")


def _exp_step(module: str, log: str, args: str) -> Step:
    env = (*CACHE_ENV.items(), ("XLA_PYTHON_CLIENT_MEM_FRACTION", EXP_MEM_FRACTION))
    return Step(module, f"{args} {EXP_COMMON}", log=log, concurrent=True, env=env,
                stop_signal=signal.SIGINT, reserve_s=40)


def _ablation(rule: str) -> Step:
    sel = "--backbones=" if rule == "sdac" else f"--backbones esac_flow --rules {rule} --no-sdac"
    return _exp_step("experiments.exploration_ablation", f"ablation_{rule}.log",
                     f"--envs {{env}} {sel} --checkpoint-dir {EXP}/ck_ablation "
                     f"--out {EXP}/ablation.jsonl")


def _read(path: str) -> str:
    with open(path) as f:
        return f.read()


def _finish_experiments(out: str, values: dict[str, str]) -> None:
    """The collapse figures (its independent arm is the ablation's TIDE group), the ablation's
    report with the paper's Table 3, then the logs' tails and the results copied to OUTDIR."""
    tide = [g for g in sorted(glob.glob(f"{EXP}/ck_ablation/*/group.json"))
            if json.loads(_read(g)).get("overrides", {}).get("exploration") == "tide"]
    imp = ["--independent-from", f"{EXP}/ablation.jsonl", os.path.dirname(tide[0])] if tide else []
    for argv in (["experiments.collapse", "--plot-only", "--out-dir", f"{EXP}/collapse", *imp],
                 ["experiments.report", f"{EXP}/ablation.jsonl", "--out-dir", f"{EXP}/ablation",
                  "--with-paper", "table3"]):
        p = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True)
        print("\n".join(_quiet((p.stdout + p.stderr).splitlines())[-12:]))
    for log in sorted(glob.glob(os.path.join(out, "*.log"))):
        print(f"==> {os.path.basename(log)}\n" + "\n".join(_read(log).splitlines()[-4:]))
    for src in [f"{EXP}/collapse", f"{EXP}/ablation", *glob.glob(f"{EXP}/*.jsonl")]:
        if os.path.isdir(src):
            shutil.copytree(src, os.path.join(out, os.path.basename(src)), dirs_exist_ok=True)
        elif os.path.exists(src):
            shutil.copy(src, out)


RECIPES: dict[str, Recipe] = {
    "throughput": Recipe(
        "training throughput of the core methods and Brax SAC, paper protocol then 1024 envs",
        (_tp("paper,parallel", CORE + ",sac_fresh_reset", 1.0, "throughput.log"),)),
    "learn": Recipe(
        "a 3-seed esac_flow Ant learning run (paper settings) until the time is up",
        (LEARN,), finish=_drop_tensorboard),
    "core": Recipe(
        "the throughput table, then the learning run with the time left",
        (_tp("paper,parallel", CORE, 0.62, "throughput.log"), LEARN), finish=_drop_tensorboard),
    "parallel": Recipe(
        "1024 envs x 16 updates with Brax SAC, then 4096 envs x 64 updates, then the kernel sweep",
        (_tp("parallel", PARALLEL, 0.68, "throughput.log"),
         _tp("massive", MASSIVE, 0.70, "throughput_massive.log", "--no-brax"),
         Step("benchmarks.kernel_sweep", KERNEL_SWEEP, 1.0, "kernel_sweep.log"))),
    "profile": Recipe(
        "the kernel sweep, the per-part profile (bf16, bf16_act), the paper-protocol speed levers",
        (Step("benchmarks.kernel_sweep", KERNEL_SWEEP, 0.18, "kernel_sweep.log"),
         Step("benchmarks.profile", "--env ant --precision bf16,bf16_act --no-fused "
              "--out {out}/profile.jsonl", 0.55, "profile.log"),
         _tp("paper", PAPER_LEVERS, 1.0, "throughput_paper.log", "--no-brax"))),
    "levers": Recipe(
        "the paper protocol's iteration time at 1 and 5 seeds: the default and each lever "
        "(hoist_first_layer, bf16, bf16_act, chain_unroll=20) compiled and timed in one process, "
        "with the matmul ceilings; ~9 minutes",
        (Step("benchmarks.levers", "--env ant --seeds {seeds} --variants {variants} --iters "
              "{iters} --compile-workers {workers} --out {out}/levers.jsonl", 1.0, "levers.log",
              env=tuple(CACHE_ENV.items())),),
        params=(("seeds", "1,5"), ("variants", "default,hoist,bf16,bf16_act,unroll20"),
                ("iters", "100"), ("workers", "5"))),
    "chain": Recipe(
        "the whole-chain kernel (exact and approx_math) alone against the per-step one, and the "
        "fused critic read against XLA's (its GPU parity check), then in "
        "training at 5 seeds beside the default and mosaic_approx, with and without the fused "
        "critic reads; ~10 minutes",
        (Step("benchmarks.kernel_sweep", "--block-rows 128 --col-tiles 0 --tile-loops 0 --mosaic "
              "2x2a --whole-chain 2x2a,2x2 --critic-fan-in 35 --out {out}/kernel_sweep.jsonl", 0.35,
              "kernel_sweep.log", env=tuple(CACHE_ENV.items())),
         Step("benchmarks.levers", "--env ant --seeds 5 --variants default,mosaic_approx,"
              "critic+mosaic_approx,chain+mosaic_approx,chain+critic+mosaic_approx --iters 100 "
              "--compile-workers 8 --out {out}/levers.jsonl", 1.0, "levers.log",
              env=tuple(CACHE_ENV.items())))),
    "parity": Recipe(
        "the learning-curve parity cells of bf16_act and the closed-form Mish gradient (campaign "
        "cells 36 and 37: Ant, 3 seeds, `steps` env steps each, resumed from OUTDIR/campaign), "
        "then their one-seed iteration times beside the default, the policy loss's fit alone at "
        "5 seeds, and the whole-chain kernel at the acting (1,640) and a' (160) rows",
        (Step("experiments.campaign", "run --cells 36,37 --num-timesteps {steps} --dir "
              "{out}/campaign --seconds {cell_seconds}", 1.0, "campaign.log",
              env=tuple(CACHE_ENV.items())),
         Step("benchmarks.levers", "--env ant --seeds 1 --variants default,mish_cf,bf16_act,"
              "bf16_act+mish_cf --iters 100 --compile-workers 8 --out {out}/levers.jsonl", 0.5,
              "levers.log", env=tuple(CACHE_ENV.items())),
         Step("benchmarks.fit_cost", "--seeds 5 --time --out {out}/fit_cost.jsonl", 0.4,
              "fit_cost.log"),
         Step("benchmarks.kernel_sweep", "--rows 1640 --block-rows 128 --col-tiles 0 "
              "--tile-loops 0 --mosaic '' --whole-chain 1x2ap,2x2ap --out {out}/kernel_sweep.jsonl",
              0.5, "kernel_sweep_1640.log"),
         Step("benchmarks.kernel_sweep", "--rows 160 --block-rows 128 --col-tiles 0 "
              "--tile-loops 0 --mosaic '' --whole-chain 1x2a,1x4a,2x2a --out "
              "{out}/kernel_sweep.jsonl", 1.0, "kernel_sweep_160.log")),
        params=(("steps", "200000"), ("cell_seconds", "1100"))),
    "scaling": Recipe(
        "esac_flow throughput against seeds in one program (paper protocol; bf16 at 5) and envs",
        (Step("benchmarks.scaling", "--env ant --seeds {seeds} --num-envs {envs} --precision "
              "default,bf16@5 --compile-workers {workers} --out {out}/scaling.jsonl", 1.0,
              "scaling.log"),),
        params=(("seeds", "1,5,16"), ("envs", "4096"), ("workers", "5"))),
    "flags": Recipe(
        "XLA GPU flag sets against the default flags, esac_flow TIDE at the paper protocol",
        (Step("benchmarks.xla_flags", "--env ant --setting paper --methods esac_flow_tide "
              "--timeout {set_timeout} --out {out}/xla_flags.jsonl", 1.0, "xla_flags.log"),),
        params=(("set_timeout", "90"),)),
    "devices": Recipe(
        "one esac_flow Ant sweep on one GPU and on every GPU of the machine",
        (Step("benchmarks.devices", "--env ant --preset esac_flow --num-seeds {seeds} "
              "--num-timesteps {steps} --out {out}/devices.jsonl", 1.0, "devices.log"),),
        params=(("seeds", "8"), ("steps", "20000"))),
    "experiments": Recipe(
        "the exploration ablation (Ant, flow: TIDE, UCB, Thompson; SDAC), the collapse "
        "experiment's shared arm and the main table's Ant SAC row: six processes on one GPU, "
        "resumed from runs/exp",
        (_exp_step("experiments.collapse", "collapse_shared.log", f"--env {{env}} --modes shared "
                   f"--out-dir {EXP}/collapse --checkpoint-dir {EXP}/ck_collapse"),
         *(_ablation(r) for r in ("tide", "ucb", "thompson", "sdac")),
         _exp_step("experiments.main_table", "main_sac.log", f"--envs {{env}} --presets sac "
                   f"--checkpoint-dir {EXP}/ck_main --out {EXP}/main.jsonl")),
        # env and override (config fields of every run): a CPU smoke run of the recipe at toy size
        params=(("steps", "60000"), ("evals", "24"), ("env", "ant"), ("override", "")),
        finish=_finish_experiments),
}


# ----------------------------------------------------------------------------- runner
def _quiet(lines: Sequence[str]) -> list[str]:
    return [ln for ln in lines if not NOISE.search(ln)]


def _values(recipe: Recipe, out: str, settings: Sequence[str]) -> dict[str, str]:
    """The recipe's parameters with KEY=VALUE settings applied (ValueError names a bad one)."""
    values = dict(recipe.params)
    for s in settings:
        key, eq, value = s.partition("=")
        if not eq or key not in values:
            allowed = ", ".join(values) or "none"
            raise ValueError(f"{s!r} is not KEY=VALUE of this recipe's parameters ({allowed})")
        values[key] = value
    return {**values, "out": out}


class _Running:
    """One step's process (its own process group, so a stop reaches its children too) and the
    thread that copies its filtered output to the log and, unless concurrent, to stdout."""

    def __init__(self, step: Step, values: dict[str, str], out: str, limit_s: int):
        self.step, self.limit_s, self.stopped = step, max(limit_s, 1), False
        env = dict(os.environ, **dict(step.env))
        argv = [sys.executable, "-m", step.module, *step.argv(values)]
        self.log = open(os.path.join(out, step.log or step.module.split(".")[-1] + ".log"), "w")
        print(f"[recipes] {step.module} with {self.limit_s}s: {shlex.join(argv[3:])}", flush=True)
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, env=env, start_new_session=True)
        self.copier = threading.Thread(target=self._copy, daemon=True)
        self.copier.start()

    def _copy(self) -> None:
        for line in self.proc.stdout:
            if NOISE.search(line):
                continue
            self.log.write(line)
            self.log.flush()
            if not self.step.concurrent:
                print(line, end="", flush=True)

    def wait(self) -> int:
        try:
            self.proc.wait(timeout=max(self.limit_s - (time.monotonic() - self.t0), 0.1))
        except subprocess.TimeoutExpired:
            print(f"[recipes] {self.step.module}: stopped at its {self.limit_s}s", flush=True)
            self.stopped = True
            self._signal(self.step.stop_signal)
            try:
                self.proc.wait(timeout=self.step.grace_s)
            except subprocess.TimeoutExpired:
                self._signal(signal.SIGKILL)
                self.proc.wait()
        self.copier.join(timeout=5)
        self.log.close()
        return self.proc.returncode

    def _signal(self, sig: int) -> None:
        try:
            os.killpg(self.proc.pid, sig)
        except ProcessLookupError:
            pass


def _device_info(out: str) -> None:
    lines = []
    if shutil.which("nvidia-smi"):
        q = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total,driver_version",
                            "--format=csv,noheader"], capture_output=True, text=True)
        lines.append(q.stdout.strip())
    code = ("import jax, mujoco, brax; "
            "print(jax.__version__, mujoco.__version__, brax.__version__, jax.devices())")
    v = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    lines += _quiet((v.stdout + v.stderr).strip().splitlines())
    text = "\n".join(lines) + "\n"
    print(text, end="")
    with open(os.path.join(out, "device.txt"), "w") as f:
        f.write(text)


def run_recipe(recipe: Recipe, out: str, seconds: int, values: dict[str, str],
               device_info: bool = True) -> int:
    """Runs the steps in order (each concurrent run of steps as one group) within `seconds`.
    Returns 1 if a step failed other than by its time limit, else 0."""
    t0 = time.monotonic()
    os.makedirs(out, exist_ok=True)
    if device_info:
        _device_info(out)
    failed = False
    steps = list(recipe.steps)
    while steps:
        group = [steps.pop(0)]
        while group[0].concurrent and steps and steps[0].concurrent:
            group.append(steps.pop(0))
        left = seconds - (time.monotonic() - t0) - END_RESERVE_S
        running = [_Running(s, values, out, int((left - s.reserve_s) * s.share)) for s in group]
        for r in running:
            code = r.wait()
            if code and not r.stopped:
                print(f"[recipes] {r.step.module} exited with {code}", flush=True)
                failed = True
    if recipe.finish is not None:
        recipe.finish(out, values)
    print(f"total {time.monotonic() - t0:.0f}s")
    return 1 if failed else 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.recipes", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("name", nargs="?", help=f"one of {', '.join(RECIPES)}")
    p.add_argument("outdir", nargs="?", help="where the rows, logs and figures go")
    p.add_argument("seconds", nargs="?", help="the whole job's time budget")
    p.add_argument("settings", nargs="*", metavar="KEY=VALUE", help="the recipe's parameters")
    p.add_argument("--list", action="store_true", help="print every recipe and its parameters")
    a = p.parse_args(argv)
    if a.list:
        for name, r in RECIPES.items():
            params = " ".join(f"{k}={v!r}" for k, v in r.params)
            print(f"{name}: {r.doc}" + (f" [{params}]" if params else ""))
        return 0
    if a.name not in RECIPES:
        p.error(f"unknown recipe {a.name!r}; allowed: {', '.join(RECIPES)}")
    if a.outdir is None or a.seconds is None:
        p.error("give NAME OUTDIR SECONDS")
    if not a.seconds.isdigit() or int(a.seconds) <= END_RESERVE_S:
        p.error(f"SECONDS must be an integer above {END_RESERVE_S}, got {a.seconds!r}")
    recipe = RECIPES[a.name]
    try:
        values = _values(recipe, os.path.abspath(a.outdir), a.settings)
    except ValueError as e:
        p.error(str(e))
    return run_recipe(recipe, values["out"], int(a.seconds), values)


if __name__ == "__main__":
    sys.exit(main())
