r"""The paper's Table 1: ESAC (FM), ESAC (Diff), SDAC and SAC on seven MuJoCo tasks, 5 seeds,
the paper's budgets (5 vectorised envs, episodes of 1000 steps, 10 evaluations): 5M env steps
on humanoid, 1M on the others (`BUDGETS`), unless --num-timesteps sets one budget for all.

    python -m experiments.main_table --out results/main.jsonl [--envs ant,hopper] \
        [--presets esac_flow,sdac] [--num-timesteps 1000000] [--override updates_per_step=4] \
        [--with-paper] [--report-dir DIR]

Runs (or resumes) the sweep, then prints the table; --with-paper adds the paper's row under each
method. Swimmer is in the paper but not among the Brax MJX envs, so it is not in the default grid.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from experiments import report
from experiments.cli_args import add_flags
from experiments.sweep import (
    add_common_override_arg,
    add_run_args,
    common_overrides,
    run_kwargs,
    run_sweep,
)

PRESETS = ("esac_flow", "esac_diffusion", "sdac", "sac")
ENVS = ("ant", "halfcheetah", "hopper", "walker2d", "humanoid", "reacher", "pusher")

# The paper's training budgets in env steps per seed ("1M environment steps except Humanoid which
# runs for 5M"); an env not named here gets DEFAULT_BUDGET.
DEFAULT_BUDGET = 1_000_000
BUDGETS = {"humanoid": 5_000_000}


def budget(env: str, num_timesteps: int | None = None) -> int:
    """Env steps per seed for `env`: `num_timesteps` if given, else the paper's budget."""
    return int(num_timesteps) if num_timesteps is not None else BUDGETS.get(env, DEFAULT_BUDGET)


# Our preset -> the paper's method name in PAPER_TABLE1.
PAPER_NAMES = {"esac_flow": "ESAC (FM)", "esac_diffusion": "ESAC (Diff)", "sdac": "SDAC",
               "sac": "SAC"}

# Table 1 of the paper ("Final evaluation return on MuJoCo locomotion tasks, mean ± std over 5
# seeds"), transcribed from the paper's text: {method: {env: (mean, std)}}. The
# paper's -v4 Gymnasium tasks under our Brax env names.
PAPER_TABLE1: dict[str, dict[str, tuple[float, float]]] = {
    "PPO": {"ant": (3320, 945), "halfcheetah": (4715, 810), "hopper": (3155, 220),
            "walker2d": (4220, 740), "humanoid": (1015, 280), "reacher": (-7.56, 10.68),
            "pusher": (-27.52, 3.40), "swimmer": (84.5, 12.4)},
    "TD3": {"ant": (3690, 1180), "halfcheetah": (8345, 645), "hopper": (1855, 985),
            "walker2d": (2640, 1190), "humanoid": (5705, 405), "reacher": (-3.19, 0.04),
            "pusher": (-25.23, 0.96), "swimmer": (71.9, 15.3)},
    "SAC": {"ant": (2480, 820), "halfcheetah": (8745, 415), "hopper": (3110, 345),
            "walker2d": (3110, 950), "humanoid": (2945, 2415), "reacher": (-61.58, 58.11),
            "pusher": (-34.28, 1.16), "swimmer": (63.5, 10.2)},
    "QSM": {"ant": (870, 195), "halfcheetah": (10495, 510), "hopper": (2715, 510),
            "walker2d": (2480, 805), "humanoid": (5520, 480), "reacher": (-4.45, 0.45),
            "pusher": (-83.18, 2.20), "swimmer": (57.0, 7.7)},
    "DIPO": {"ant": (1020, 145), "halfcheetah": (9285, 720), "hopper": (1245, 690),
             "walker2d": (2050, 1380), "humanoid": (4790, 985), "reacher": (-3.28, 0.03),
             "pusher": (-32.11, 0.44), "swimmer": (46.7, 2.9)},
    "DACER": {"ant": (4080, 615), "halfcheetah": (11055, 285), "hopper": (3145, 145),
              "walker2d": (3275, 1640), "humanoid": (2880, 3210), "reacher": (-3.12, 0.07),
              "pusher": (-31.02, 0.18), "swimmer": (103.0, 45.8)},
    "QVPO": {"ant": (745, 290), "halfcheetah": (7195, 1015), "hopper": (2810, 555),
             "walker2d": (2415, 1095), "humanoid": (445, 95), "reacher": (-35.89, 13.25),
             "pusher": (-134.21, 1.08), "swimmer": (53.4, 5.0)},
    "DPPO": {"ant": (95, 35), "halfcheetah": (1245, 415), "hopper": (2245, 580),
             "walker2d": (1085, 720), "humanoid": (510, 75), "reacher": (-5.62, 1.67),
             "pusher": (-95.45, 11.87), "swimmer": (106.1, 6.5)},
    "DPMD": {"ant": (5520, 245), "halfcheetah": (11750, 670), "hopper": (3220, 85),
             "walker2d": (4280, 320), "humanoid": (6710, 525), "reacher": (-3.18, 0.08),
             "pusher": (-30.18, 0.33), "swimmer": (84.33, 34.56)},
    "SDAC": {"ant": (798, 190), "halfcheetah": (11949, 659), "hopper": (2472, 993),
             "walker2d": (3176, 782), "humanoid": (5766, 386), "reacher": (-3.43, 0.41),
             "pusher": (-32.28, 4.98), "swimmer": (83.84, 16.9)},
    "ESAC (Diff)": {"ant": (4043, 617), "halfcheetah": (11310, 728), "hopper": (2284, 1147),
                    "walker2d": (4172, 483), "humanoid": (6493, 672), "reacher": (-3.84, 1.96),
                    "pusher": (-31.52, 5.88), "swimmer": (77.05, 16.04)},
    "ESAC (FM)": {"ant": (5646, 1001), "halfcheetah": (10328, 1119), "hopper": (2759, 437),
                  "walker2d": (4305, 529), "humanoid": (6773, 510), "reacher": (-3.03, 0.87),
                  "pusher": (-28.90, 4.53), "swimmer": (107.83, 23.82)},
}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.main_table", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(p, envs=list(ENVS), presets=list(PRESETS), out="results/main_table.jsonl")
    p.add_argument("--with-paper", action="store_true", help="show the paper's Table 1 rows too")
    p.add_argument("--report-dir", default=None, help="also write tables.md and curve PNGs here")
    p.add_argument("--report-only", action="store_true",
                   help="print the table of --out; train nothing")
    add_common_override_arg(p)
    add_run_args(p)
    p.set_defaults(num_timesteps=None)  # None: each env's budget from BUDGETS
    args = p.parse_args(argv)
    common = common_overrides(p, args)
    # One sweep per budget, in --envs order. Presets and overrides are the same in every sweep, so
    # the first one's checks cover them; env names are checked here, before anything trains.
    runs: dict[int, list[str]] = {}
    for env in args.envs:
        runs.setdefault(budget(env, args.num_timesteps), []).append(env)
    grids = [({"presets": args.presets, "envs": es, "num_seeds": args.num_seeds,
               "overrides": [common]}, {**run_kwargs(args), "num_timesteps": n})
             for n, es in runs.items()]
    from esac_mjx import envs

    try:
        for env in args.envs:
            envs.check_name(env)
        rows = [] if args.report_only else [r for grid, kw in grids
                                            for r in run_sweep(grid, args.out, **kw)]
    except ValueError as e:  # raised before anything trains
        p.error(str(e))
    paper = (PAPER_TABLE1, PAPER_NAMES) if args.with_paper else (None, None)
    print(report.render(args.out, args.report_dir, paper=paper[0], paper_names=paper[1]), end="")
    return 1 if any("error" in r for r in rows) else 0


if __name__ == "__main__":
    sys.exit(main())
