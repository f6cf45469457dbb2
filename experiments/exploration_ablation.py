"""Table 3: thompson / ucb / tide x diffusion / flow (and SDAC's best-of-N with K = 1), seeds
vmapped, on Ant, Hopper and Walker2d; final return mean ± std and learning curves.

python -m experiments.exploration_ablation --num-timesteps 1000000 --num-seeds 5 \
    --out ablation.jsonl"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from experiments import report
from experiments.cli_args import add_flags, csv
from experiments.sweep import (
    add_common_override_arg,
    add_run_args,
    common_overrides,
    run_kwargs,
    run_sweep,
)

RULES = ("thompson", "ucb", "tide")
# Paper Table 3 (single seed, seed 100, 1M steps; 5M for Humanoid).
PAPER_TABLE3 = {
    ("ant", "diffusion"): (2412, 3308, 4186), ("ant", "flow"): (4391, 4357, 5733),
    ("walker2d", "diffusion"): (3987, 3697, 4555), ("walker2d", "flow"): (4120, 2722, 4489),
    ("hopper", "diffusion"): (2197, 2696, 3263), ("hopper", "flow"): (2200, 2554, 2817),
    ("humanoid", "diffusion"): (6044, 6631, 6493), ("humanoid", "flow"): (5578, 6674, 6597),
    ("halfcheetah", "diffusion"): (12054, 12431, 12186),
    ("halfcheetah", "flow"): (11816, 11717, 10328),
}
_BACKBONE_PRESET = {"diffusion": "esac_diffusion", "flow": "esac_flow"}
_PAPER_METHOD = {"diffusion": "ESAC (Diff)", "flow": "ESAC (FM)"}

# Table 3 in the report's form, {paper method: {env: (value, None)}} (one seed, so no std), and
# the method labels (report.method_label) of our runs of them.
PAPER_TABLE3_ROWS: dict[str, dict[str, tuple[float, None]]] = {}
PAPER_NAMES: dict[str, str] = {}
for (_env, _bb), _vals in PAPER_TABLE3.items():
    for _rule, _v in zip(RULES, _vals):
        _name = f"{_PAPER_METHOD[_bb]}, {_rule}"
        PAPER_TABLE3_ROWS.setdefault(_name, {})[_env] = (_v, None)
        PAPER_NAMES[report.method_label(_BACKBONE_PRESET[_bb], {"exploration": _rule})] = _name


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.exploration_ablation",
                                description=__doc__)
    add_flags(p, envs=["ant", "hopper", "walker2d"], out="ablation.jsonl")
    p.add_argument("--backbones", type=csv, default=["esac_diffusion", "esac_flow"])
    p.add_argument("--rules", type=csv, default=list(RULES))
    p.add_argument("--no-sdac", action="store_true", help="leave out SDAC (best_of_n, K = 1)")
    p.add_argument("--report-dir", default=None)
    p.add_argument("--with-paper", action="store_true", help="show the paper's Table 3 values too")
    add_common_override_arg(p)
    add_run_args(p)
    a = p.parse_args(argv)
    common = common_overrides(p, a)   # SDAC's runs get them too
    grid = {"presets": a.backbones, "envs": a.envs, "num_seeds": a.num_seeds,
            "overrides": [{**common, "exploration": r} for r in a.rules]}
    run_sweep(grid, a.out, **run_kwargs(a))
    if not a.no_sdac:
        run_sweep({"presets": ["sdac"], "envs": a.envs, "num_seeds": a.num_seeds,
                   "overrides": [common]}, a.out, **run_kwargs(a))
    paper = (PAPER_TABLE3_ROWS, PAPER_NAMES) if a.with_paper else (None, None)
    print(report.render(a.out, a.report_dir, paper=paper[0], paper_names=paper[1]), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
