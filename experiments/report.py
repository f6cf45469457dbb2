"""Tables and learning curves from a sweep's JSONL.

    python -m experiments.report results.jsonl --out-dir report/ [--with-paper table1|table3|table4]

writes report/tables.md and report/curves_<env>.png and prints the table. A cell is
"mean ± std" over seeds (population std, ddof=0) of each seed's final evaluation return; the best
mean per environment is bold; "(n=k)" marks a cell with fewer seeds than the table's most. If a
group ran more than once, each seed's latest final row counts. With paper numbers, a
"<method> (paper)" row follows each of our methods that the paper reports: looked up by label, or
else by `method_label` (the label without schedule overrides and overrides that repeat the
preset's own value). The table's labels still show every override.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import textwrap
from collections.abc import Iterable, Sequence

from esac_mjx import presets
from experiments.sweep import config_overrides, label_of, read_rows

Paper = dict[str, dict[str, tuple[float, float | None]]]   # std None: a single-seed value


# Fields that set how much a run trains, not which method it is (like num_timesteps and num_envs,
# which are not overrides): a paper row is a reference at the paper's own budget either way.
SCHEDULE_FIELDS = ("updates_per_step",)


def method_label(preset: str, overrides: dict | None) -> str:
    """The label of the method a run is, for finding the paper's number: schedule overrides and
    overrides equal to the preset's own value left out."""
    ov = config_overrides(dict(overrides or {}))
    if preset not in presets.names():
        return label_of(preset, ov)
    own = presets.get(preset)
    kept = {k: v for k, v in ov.items()
            if k not in SCHEDULE_FIELDS and getattr(own, k, object()) != v}
    return label_of(preset, kept)


def _rows(jsonl: str | Iterable[dict]) -> list[dict]:
    return read_rows(jsonl) if isinstance(jsonl, (str, os.PathLike)) else list(jsonl)


def _digits(mean: float) -> int:
    a = abs(mean)
    return 0 if a >= 100 else 1 if a >= 10 else 2


def _fmt(mean: float, std: float) -> str:
    nd = _digits(mean)
    return f"{mean:.{nd}f} ± {std:.{nd}f}"


def _fmt_paper(mean: float, std: float | None) -> str:
    return f"{mean:g}" if std is None else f"{mean:g} ± {std:g}"


def _mean_std(xs: Sequence[float]) -> tuple[float, float]:
    m = sum(xs) / len(xs)
    return m, math.sqrt(sum((x - m) ** 2 for x in xs) / len(xs))


class _Collected:
    """Rows sorted into methods x envs: final returns per seed, curve points of `field` (epoch
    rows without a finite value of it are left out), failures."""

    def __init__(self, rows: list[dict], field: str = "eval_return_mean"):
        settings = {(r["num_timesteps"], r["num_envs"], r["episode_length"]) for r in rows}
        varying = [i for i in range(3) if len({s[i] for s in settings}) > 1]
        names = ("T", "E", "L")
        self.methods: list[tuple[str, str]] = []    # (label, base label), first-seen order
        self.method_of: dict[str, str] = {}          # base label -> method_label
        self.envs: list[str] = []
        self.final: dict[tuple[str, str], dict[int, dict]] = {}
        self.failed: set[tuple[str, str]] = set()
        self.partial: set[tuple[str, str]] = set()
        epoch_rows: dict[tuple[str, str, str], list[dict]] = {}  # (label, env, run_id) -> rows
        runs_seen: dict[tuple[str, str], list[str]] = {}
        for r in rows:
            base = r.get("label") or label_of(r["preset"], r.get("overrides"))
            setting = (r["num_timesteps"], r["num_envs"], r["episode_length"])
            suffix = " ".join(f"{names[i]}={setting[i]}" for i in varying)
            label = f"{base} [{suffix}]" if suffix else base
            if (label, base) not in self.methods:
                self.methods.append((label, base))
                self.method_of[base] = method_label(r["preset"], r.get("overrides"))
            env = r["env"]
            if env not in self.envs:
                self.envs.append(env)
            cell = (label, env)
            if "error" in r:
                self.failed.add(cell)
            elif r.get("final"):
                self.final.setdefault(cell, {})[int(r["seed"])] = r  # later rows win
            else:
                epoch_rows.setdefault((label, env, r.get("run_id", "")), []).append(r)
                runs = runs_seen.setdefault(cell, [])
                if r.get("run_id", "") not in runs:
                    runs.append(r.get("run_id", ""))
        # Curves: the runs that produced the final rows; else (still running) the latest run.
        self.curve: dict[tuple[str, str], list[tuple[int, float, float, int]]] = {}
        for cell, runs in runs_seen.items():
            if cell in self.final:
                want = {(r.get("run_id", ""), s) for s, r in self.final[cell].items()}
            else:
                self.partial.add(cell)
                want = {(runs[-1], r["seed"]) for r in epoch_rows[(*cell, runs[-1])]}
            by_step: dict[int, list[float]] = {}
            for run in runs:
                for r in epoch_rows[(*cell, run)]:
                    v = r.get(field)
                    if (run, r["seed"]) in want and v is not None and math.isfinite(v):
                        by_step.setdefault(int(r["env_steps"]), []).append(float(v))
            if by_step:
                self.curve[cell] = [(s, *_mean_std(v), len(v))
                                    for s, v in sorted(by_step.items())]


def tables(jsonl: str | Iterable[dict], *, paper: Paper | None = None,
           paper_names: dict[str, str] | None = None, envs: Sequence[str] | None = None,
           per_seed: bool = False) -> str:
    """Markdown table: a row per method (preset + overrides label), a column per env, cells
    "mean ± std" over seeds of the final eval return, best mean per env bold; `per_seed` adds
    each seed's return in seed order ("412 ± 80 (seeds 0/1/2: 330 / 381 / 525)", at the
    mean's precision). `paper` =
    {paper method: {env: (mean, std)}} and `paper_names` = {our label: paper method} add a
    "<paper method> (paper)" row under each matching method."""
    c = _Collected(_rows(jsonl))
    envs = list(envs) if envs is not None else c.envs
    paper_names = paper_names or {}
    stats: dict[tuple[str, str], tuple[float, float, int]] = {}
    for cell, by_seed in c.final.items():
        xs = [float(r["eval_return_mean"]) for r in by_seed.values()]
        stats[cell] = (*_mean_std(xs), len(xs))
    n_max = max((n for _, _, n in stats.values()), default=0)
    best = {}
    for env in envs:
        means = [stats[(m, env)][0] for m, _ in c.methods if (m, env) in stats]
        if means:
            best[env] = max(means)

    lines = ["| method | " + " | ".join(envs) + " |", "|---" * (len(envs) + 1) + "|"]
    for label, base in c.methods:
        cells = []
        for env in envs:
            cell = (label, env)
            if cell in stats:
                m, s, n = stats[cell]
                text = _fmt(m, s)
                if m == best.get(env):
                    text = f"**{text}**"
                if n < n_max:
                    text += f" (n={n})"
                if per_seed:
                    seeds = sorted(c.final[cell])
                    values = [float(c.final[cell][i]["eval_return_mean"]) for i in seeds]
                    text += (f" (seed{'s' * (len(seeds) > 1)} {'/'.join(map(str, seeds))}: "
                             + " / ".join(f"{v:.{_digits(m)}f}" for v in values) + ")")
            elif cell in c.failed:
                text = "failed"
            elif cell in c.partial:
                pts = c.curve.get(cell) or []
                text = (f"running ({_fmt(pts[-1][1], pts[-1][2])} at {pts[-1][0]})" if pts
                        else "running")
            else:
                text = "–"
            cells.append(text)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
        pname = paper_names.get(base, paper_names.get(c.method_of[base]))
        if paper is not None and pname in paper:
            pcells = [_fmt_paper(*paper[pname][e]) if e in paper[pname] else "–" for e in envs]
            lines.append(f"| {pname} (paper) | " + " | ".join(pcells) + " |")
    return "\n".join(lines) + "\n"


def paper_table(paper: Paper, envs: Sequence[str]) -> str:
    """The transcribed paper table alone, as markdown (for reference)."""
    lines = ["| method (paper) | " + " | ".join(envs) + " |", "|---" * (len(envs) + 1) + "|"]
    for name, row in paper.items():
        lines.append(f"| {name} | " + " | ".join(_fmt_paper(*row[e]) if e in row else "–"
                                                 for e in envs) + " |")
    return "\n".join(lines) + "\n"


def curves(jsonl: str | Iterable[dict], out_dir: str, *,
           envs: Sequence[str] | None = None, field: str = "eval_return_mean") -> list[str]:
    """One learning-curve PNG per env: `field` of the epoch rows against env steps, mean over
    seeds with a ± std band per method (out_dir/curves_<env>.png for the eval return, else
    out_dir/<field>_<env>.png; an env where no method has the field gets none). Returns the
    paths written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = _Collected(_rows(jsonl), field)
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for env in (list(envs) if envs is not None else c.envs):
        fig, ax = plt.subplots(figsize=(6.4, 4.2))
        drawn = 0
        for label, _ in c.methods:
            pts = c.curve.get((label, env))
            if not pts:
                continue
            x = [p[0] for p in pts]
            m = [p[1] for p in pts]
            s = [p[2] for p in pts]
            n = max(p[3] for p in pts)
            (line,) = ax.plot(x, m, label=textwrap.fill(f"{label} (n={n})", 60))
            ax.fill_between(x, [a - b for a, b in zip(m, s)], [a + b for a, b in zip(m, s)],
                            color=line.get_color(), alpha=0.2, linewidth=0)
            drawn += 1
        if not drawn:
            plt.close(fig)
            continue
        ax.set_title(env)
        ax.set_xlabel("env steps")
        what = "eval return" if field == "eval_return_mean" else field
        ax.set_ylabel(f"{what} (mean ± std over seeds)")
        ax.grid(alpha=0.3)
        # Under the axes: labels with overrides are long.
        ax.legend(fontsize="small", loc="upper center", bbox_to_anchor=(0.5, -0.14), frameon=False)
        name = "curves" if field == "eval_return_mean" else field
        path = os.path.join(out_dir, f"{name}_{env}.png")
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
        paths.append(path)
    return paths


def _paper(which: str | None) -> tuple[Paper | None, dict[str, str] | None]:
    if which == "table3":
        from experiments.exploration_ablation import PAPER_NAMES, PAPER_TABLE3_ROWS
        return PAPER_TABLE3_ROWS, PAPER_NAMES
    if which == "table1":
        from experiments.main_table import PAPER_NAMES, PAPER_TABLE1
        return PAPER_TABLE1, PAPER_NAMES
    if which == "table4":
        from experiments.capacity import PAPER_NAMES, PAPER_TABLE4
        return PAPER_TABLE4, PAPER_NAMES
    return None, None


def write_report(jsonl: str, out_dir: str, *, paper: Paper | None = None,
                 paper_names: dict[str, str] | None = None) -> str:
    """tables.md and the curve PNGs into out_dir; returns the table."""
    table = tables(jsonl, paper=paper, paper_names=paper_names)
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, "tables.md"), "w") as f:
        f.write(f"Final evaluation return (mean ± std over seeds) from `{jsonl}`.\n\n{table}")
    curves(jsonl, out_dir)
    return table


def render(jsonl: str, out_dir: str | None = None, *, paper: Paper | None = None,
           paper_names: dict[str, str] | None = None) -> str:
    """The table, also written with the curves to out_dir when one is given."""
    if out_dir:
        return write_report(jsonl, out_dir, paper=paper, paper_names=paper_names)
    return tables(jsonl, paper=paper, paper_names=paper_names)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("jsonl", help="a sweep's JSONL log")
    p.add_argument("--out-dir", default="report", help="where tables.md and the PNGs go")
    p.add_argument("--with-paper", choices=("table1", "table3", "table4"), default=None,
                   help="add the paper's numbers (Table 1, 3 or 4) under each method")
    args = p.parse_args(argv)
    if not os.path.exists(args.jsonl):
        p.error(f"{args.jsonl} does not exist")
    paper, names = _paper(args.with_paper)
    print(write_report(args.jsonl, args.out_dir, paper=paper, paper_names=names), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
