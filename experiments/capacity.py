r"""The paper's Table 4 (Appendix H): is ESAC's gain capacity? SDAC with a 512-wide actor only
(critics kept at 256: widening SDAC's critics collapses it), SAC widened to 512 (actor and
critics), against ESAC K=5 (esac_flow, esac_diffusion) and, unless --no-base, the unscaled SDAC
and SAC. Prints each method's trainable parameter count (actor + critics, no targets or optimizer
state) at Ant's observation/action sizes, then runs (or resumes) the sweep and prints the table.

    python -m experiments.capacity --out results/capacity.jsonl [--counts-only] [--with-paper]

The paper's counts (0.43M SAC, 1.64M SAC scaled) are those of 3-hidden-layer SAC nets; our `sac`
preset has 2 hidden layers (0.23M), so --sac-layers 3 reproduces the paper's SAC budget while the
default 2 widens our preset as it is.
"""
from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from typing import Any

from experiments import report
from experiments.cli_args import add_flags
from experiments.sweep import add_run_args, label_of, run_kwargs, run_sweep

ENVS = ("ant", "walker2d", "hopper", "halfcheetah")

# Table 4 of the paper, transcribed from the paper's text ({method: {env: (mean,
# std)}}, mean ± std over 5 seeds at 1M steps; the -v4 tasks under our Brax env names).
PAPER_TABLE4: dict[str, dict[str, tuple[float, float]]] = {
    "SAC, h=256 (0.43M)": {"ant": (2480, 820), "walker2d": (3110, 950), "hopper": (3110, 345),
                           "halfcheetah": (8745, 415)},
    "SAC scaled, h=512 (1.64M)": {"ant": (4658, 940), "walker2d": (3772, 1290),
                                  "hopper": (2574, 1103), "halfcheetah": (7340, 3097)},
    "SDAC, h=256 (0.43M)": {"ant": (798, 190), "walker2d": (3176, 782), "hopper": (2472, 993),
                            "halfcheetah": (11949, 659)},
    "SDAC scaled, h_pi=512 (0.84M)": {"ant": (719, 168), "walker2d": (3275, 1180),
                                      "hopper": (2584, 716), "halfcheetah": (11478, 392)},
    "ESAC (Diff.), K=5 (1.45M)": {"ant": (4043, 617), "walker2d": (4172, 483),
                                  "hopper": (2284, 1147), "halfcheetah": (11310, 728)},
    "ESAC (FM), K=5 (1.45M)": {"ant": (5646, 1001), "walker2d": (4305, 529), "hopper": (2759, 437),
                               "halfcheetah": (10328, 1119)},
}
# The approximate parameter counts the paper gives (Ant-v4 sizes).
PAPER_PARAMS = {"SAC, h=256 (0.43M)": 0.43e6, "SAC scaled, h=512 (1.64M)": 1.64e6,
                "SDAC, h=256 (0.43M)": 0.43e6, "SDAC scaled, h_pi=512 (0.84M)": 0.84e6,
                "ESAC (Diff.), K=5 (1.45M)": 1.45e6, "ESAC (FM), K=5 (1.45M)": 1.45e6}


def methods(sac_layers: int = 2, base: bool = True) -> list[tuple[str, dict[str, Any], str]]:
    """(preset, overrides, paper method) of every Table 4 row we run."""
    wide = (512,) * sac_layers
    rows = [("sdac", {"hidden": (512, 512, 512)}, "SDAC scaled, h_pi=512 (0.84M)"),
            ("sac", {"hidden": wide, "critic_hidden": wide}, "SAC scaled, h=512 (1.64M)"),
            ("esac_flow", {}, "ESAC (FM), K=5 (1.45M)"),
            ("esac_diffusion", {}, "ESAC (Diff.), K=5 (1.45M)")]
    if base:
        rows = [("sac", {}, "SAC, h=256 (0.43M)"), ("sdac", {}, "SDAC, h=256 (0.43M)")] + rows
    return rows


# Our method label -> the paper's Table 4 row (both SAC depths, so either sweep maps).
PAPER_NAMES = {label_of(p, o): name for L in (2, 3) for p, o, name in methods(L)}


def param_counts(cfg, obs_dim: int, action_dim: int) -> dict[str, int]:
    """Trainable parameters of the actor heads and the critics (targets, optimizer state and
    log_alpha excluded), from shapes alone: nothing is allocated."""
    import jax

    from esac_mjx.agent import Agent

    st = jax.eval_shape(Agent(cfg, obs_dim, action_dim, 1).init, jax.random.PRNGKey(0))
    count = lambda tree: sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree))
    actor, critic = count(st.policy), count(st.critic)
    return {"actor": actor, "critic": critic, "total": actor + critic}


def count_table(rows: Sequence[tuple[str, dict[str, Any], str]], obs_dim: int,
                action_dim: int) -> str:
    from esac_mjx import presets

    lines = [f"Trainable parameters at obs_dim={obs_dim}, action_dim={action_dim} "
             "(actor + critics, no targets):", "",
             "| method | actor | critics | total | paper |", "|---|---|---|---|---|"]
    for preset, ov, name in rows:
        c = param_counts(presets.get(preset, **ov), obs_dim, action_dim)
        lines.append(f"| {label_of(preset, ov)} | {c['actor']:,} | {c['critic']:,} | "
                     f"{c['total'] / 1e6:.3f}M | {name} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.capacity", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(p, envs=list(ENVS))
    p.add_argument("--out", default="results/capacity.jsonl",
                   help="JSONL log (resumable; main_table's log also serves: done groups are "
                        "skipped)")
    p.add_argument("--sac-layers", type=int, choices=(2, 3), default=2,
                   help="hidden layers of scaled SAC (3 matches the paper's 1.64M)")
    p.add_argument("--no-base", action="store_true", help="skip the unscaled SAC and SDAC rows")
    p.add_argument("--counts-only", action="store_true",
                   help="print parameter counts; train nothing")
    p.add_argument("--with-paper", action="store_true", help="show the paper's Table 4 rows too")
    p.add_argument("--report-dir", default=None, help="also write tables.md and curve PNGs here")
    add_run_args(p)
    args = p.parse_args(argv)

    from esac_mjx import envs

    rows = methods(args.sac_layers, base=not args.no_base)
    print(count_table(rows, *envs.env_dims(envs.make_env("ant"))))
    if args.counts_only:
        return 0
    out = []
    try:
        for preset, ov, _ in rows:
            out += run_sweep({"presets": [preset], "envs": args.envs, "num_seeds": args.num_seeds,
                              "overrides": [ov]}, args.out, **run_kwargs(args))
    except ValueError as e:  # raised before that group trains
        p.error(str(e))
    paper = (PAPER_TABLE4, PAPER_NAMES) if args.with_paper else (None, None)
    print(report.render(args.out, args.report_dir, paper=paper[0], paper_names=paper[1]), end="")
    return 1 if any("error" in r for r in out) else 0


if __name__ == "__main__":
    sys.exit(main())
