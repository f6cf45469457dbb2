"""PNG plots of a run's metrics (matplotlib, Agg canvas: no display, no pyplot global state) and
`esac-plot`, which overlays several runs' mean +- std return curves on one figure."""
from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

Rows = list[dict[str, Any]]

# Diagnostics panels, in this order first; any other diag_* key follows.
DIAG_KEYS = ("diag_head_cosine", "diag_head_cosine_state_mean", "diag_critic_distance_ratio",
             "diag_function_distance",
             "tide_rho", "tide_beta")


# ---------------------------------------------------------------- data
def load_rows(run_dir: str) -> Rows:
    """The rows of RUN_DIR/metrics.jsonl (one per epoch per seed); unreadable lines skipped."""
    rows: Rows = []
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        return rows
    with open(path) as fh:
        for line in fh:
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut short by a kill
    return rows


def run_label(run_dir: str) -> str:
    """'env/preset' from RUN_DIR/config.json, else the directory's name."""
    try:
        with open(os.path.join(run_dir, "config.json")) as fh:
            cli = json.load(fh)["cli"]
        return f"{cli['env']}/{cli['preset']}"
    except (OSError, KeyError, TypeError, json.JSONDecodeError):
        return os.path.basename(os.path.normpath(run_dir))


def series(rows: Rows, key: str) -> tuple[np.ndarray, list[int], np.ndarray]:
    """(env steps (E,), seeds, values (E, S)) of a scalar-per-seed metric; NaN where a seed has no
    value. A repeated (seed, env step), e.g. after a resume, keeps the latest row."""
    cells: dict[tuple[int, int], float] = {}
    for r in rows:
        v = r.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or "env_steps" not in r:
            continue
        cells[(int(r["env_steps"]), int(r.get("seed", 0)))] = float(v)
    steps = sorted({s for s, _ in cells})
    seeds = sorted({k for _, k in cells})
    vals = np.full((len(steps), len(seeds)), np.nan)
    si = {s: i for i, s in enumerate(steps)}
    ki = {k: i for i, k in enumerate(seeds)}
    for (s, k), v in cells.items():
        vals[si[s], ki[k]] = v
    return np.asarray(steps, dtype=float), seeds, vals


def mean_std(vals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std over seeds (axis 1), ignoring missing (NaN) cells."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN row reads NaN
        return np.nanmean(vals, axis=1), np.nanstd(vals, axis=1)


# ---------------------------------------------------------------- drawing
def _figure(nrows: int = 1, ncols: int = 1, size: tuple[float, float] = (7.0, 4.5),
            suptitle: bool = False):
    """A figure with fixed margins in inches: matplotlib's constrained layout measures every
    text again on each draw, which doubled the time of a 12-panel diagnostics figure (~6 s)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    w, h = size
    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)
    top = 0.35 + (0.35 if suptitle else 0.0)
    fig.subplots_adjust(left=0.75 / w, right=1 - 0.2 / w, bottom=0.55 / h, top=1 - top / h,
                        wspace=0.35, hspace=0.6 if nrows > 1 else 0.2)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _save(fig, path: str) -> str:
    """Write to a temporary file and rename, so a viewer never reads half a PNG."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    fig.savefig(tmp, format="png", dpi=100)
    os.replace(tmp, path)
    return path


def _mean_band(ax, steps, vals, label=None, color=None, per_seed: bool = False):
    mean, std = mean_std(vals)
    color = color or "C0"  # one colour for the seeds' lines, the mean and the band
    if per_seed and vals.shape[1] > 1:
        for j in range(vals.shape[1]):
            ax.plot(steps, vals[:, j], color=color, alpha=0.3, lw=0.8)
    (line,) = ax.plot(steps, mean, color=color, lw=2, label=label,
                      marker="o" if len(steps) < 20 else None, ms=3)
    if vals.shape[1] > 1:
        ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2, lw=0)
    return line


def plot_returns(rows: Rows, path: str, title: str = "") -> str | None:
    """Evaluation return vs env steps: one thin line per seed, the mean and a +-std band."""
    steps, seeds, vals = series(rows, "eval_return_mean")
    if not len(steps):
        return None
    fig, axes = _figure()
    ax = axes[0, 0]
    for j, s in enumerate(seeds):
        ax.plot(steps, vals[:, j], lw=0.9, alpha=0.6, label=f"seed {s}")
    mean, std = mean_std(vals)
    ax.plot(steps, mean, color="black", lw=2, label=f"mean over {len(seeds)} seed(s)")
    if len(seeds) > 1:
        ax.fill_between(steps, mean - std, mean + std, color="black", alpha=0.15, lw=0,
                        label="± std")
    ax.set_xlabel("env steps (per seed)")
    ax.set_ylabel("eval return (deterministic)")
    ax.set_title(title or "evaluation return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=2 if len(seeds) > 6 else 1)
    return _save(fig, path)


def diag_keys(rows: Rows) -> list[str]:
    present = {k for r in rows for k, v in r.items() if isinstance(v, (int, float))}
    extra = sorted(k for k in present if k.startswith("diag_") and k not in DIAG_KEYS)
    return [k for k in DIAG_KEYS if k in present] + extra


def plot_diagnostics(rows: Rows, path: str, title: str = "") -> str | None:
    """One panel per available ensemble diagnostic / TIDE quantity; absent keys get no panel."""
    keys = diag_keys(rows)
    if not keys:
        return None
    ncols = min(3, len(keys))
    nrows = -(-len(keys) // ncols)
    fig, axes = _figure(nrows, ncols, size=(4.2 * ncols, 3.0 * nrows), suptitle=bool(title))
    for i, ax in enumerate(axes.flat):
        if i >= len(keys):
            ax.set_visible(False)
            continue
        steps, _, vals = series(rows, keys[i])
        _mean_band(ax, steps, vals, per_seed=True)
        ax.set_title(keys[i], fontsize=10)
        ax.set_xlabel("env steps", fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_throughput(rows: Rows, path: str, title: str = "") -> str | None:
    """env-steps/s of each epoch (the first epoch of a process includes compilation)."""
    epochs: dict[int, float] = {}
    for r in rows:
        v = r.get("env_steps_per_s")
        if isinstance(v, (int, float)) and "epoch" in r:
            epochs[int(r["epoch"])] = float(v)
    if not epochs:
        return None
    ep = sorted(epochs)
    y = np.asarray([epochs[e] for e in ep])
    fig, axes = _figure(size=(7.0, 3.5))
    ax = axes[0, 0]
    from matplotlib.ticker import MaxNLocator

    ax.plot(np.asarray(ep) + 1, y, marker="o", ms=3)
    pos = y[y > 0]
    if len(pos) > 1 and pos.max() / pos.min() > 20:
        ax.set_yscale("log")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("env steps / s (per seed)")
    ax.set_title((f"{title}: " if title else "")
                 + "throughput (a process's first epoch includes compilation)", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def plot_run(rows: Rows, out_dir: str, title: str = "") -> list[str]:
    """returns.png, diagnostics.png and throughput.png of one run into `out_dir`."""
    out = []
    for name, fn in (("returns.png", plot_returns), ("diagnostics.png", plot_diagnostics),
                     ("throughput.png", plot_throughput)):
        p = fn(rows, os.path.join(out_dir, name), title)
        if p:
            out.append(p)
    return out


def compare(run_dirs: Iterable[str], out: str, metric: str = "eval_return_mean") -> str:
    """Overlay each run's mean +- std (over seeds) curve of `metric`; label = env/preset."""
    run_dirs = list(run_dirs)
    labels = [run_label(d) for d in run_dirs]
    dup = {lab for lab in labels if labels.count(lab) > 1}
    labels = [f"{lab} ({os.path.basename(os.path.normpath(d))})" if lab in dup else lab
              for lab, d in zip(labels, run_dirs)]
    fig, axes = _figure(size=(8.0, 5.0))
    ax = axes[0, 0]
    drawn = 0
    for d, lab in zip(run_dirs, labels):
        steps, seeds, vals = series(load_rows(d), metric)
        if not len(steps):
            print(f"esac-plot: warning: no {metric!r} in "
                  f"{os.path.join(d, 'metrics.jsonl')}; skipped", file=sys.stderr)
            continue
        _mean_band(ax, steps, vals, label=f"{lab}, {len(seeds)} seed(s)", color=f"C{drawn % 10}")
        drawn += 1
    if not drawn:
        raise ValueError(f"none of the runs has {metric!r} in its metrics.jsonl")
    ax.set_xlabel("env steps (per seed)")
    ax.set_ylabel(metric + " (mean ± std over seeds)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out)


def main(argv: Sequence[str] | None = None) -> int:
    from esac_mjx import cli_flags
    p = argparse.ArgumentParser(
        prog="esac-plot", formatter_class=cli_flags.HelpFormatter,
        description="Overlay several esac-train runs' mean ± std (over seeds) return curves.")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR",
                   help="run directories (with metrics.jsonl)")
    p.add_argument("--out", default="compare.png", metavar="FILE", help="PNG to write")
    p.add_argument("--metric", default="eval_return_mean", help="metrics.jsonl key to plot")
    args = p.parse_args(argv)
    missing = [d for d in args.run_dirs if not os.path.exists(os.path.join(d, "metrics.jsonl"))]
    if missing:
        print(f"esac-plot: error: no metrics.jsonl in {missing}", file=sys.stderr)
        return 2
    try:
        out = compare(args.run_dirs, args.out, args.metric)
    except ValueError as e:
        print(f"esac-plot: error: {e}", file=sys.stderr)
        return 2
    print(f"[esac-plot] {len(args.run_dirs)} run(s) -> {os.path.abspath(out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
