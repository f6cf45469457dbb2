"""A CLI run's outputs beside config.json and checkpoints/: metrics.jsonl (one row per epoch per
seed), TensorBoard event files (tb/seed_<n>/, step = env steps), optionally Weights & Biases runs
(one per seed, the same keys and steps, files under wandb/), plots/*.png redrawn after an
evaluation at most once every `plot_every_s` seconds and at the end, a progress line per epoch,
and summary.md at the end.

Everything here works on the host-side metrics that `train` hands to `progress_fn` (numpy arrays
with a leading seed axis, or scalars): it never touches a device array, so it adds no host sync.
TensorBoard, W&B and plotting failures are reported as warnings and never stop training."""
from __future__ import annotations

import json
import math
import os
import sys
import time
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from esac_mjx import rundir


def _fmt_time(s: float) -> str:
    if not math.isfinite(s) or s < 0:
        return "--"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h:d}:{m:02d}:{sec:02d}" if h else f"{m:d}:{sec:02d}"


def split_seeds(metrics: dict[str, Any], num_seeds: int) -> list[dict[str, Any]]:
    """Per-seed JSON-able rows: arrays whose leading axis is the seed axis are sliced, scalars
    are repeated, anything else (e.g. the list of non-finite names) is copied as is."""
    rows: list[dict[str, Any]] = [{} for _ in range(num_seeds)]
    for k, v in metrics.items():
        if isinstance(v, (np.ndarray, np.generic, int, float, bool)) and not isinstance(v, str):
            a = np.asarray(v)
            if a.dtype.kind in "fiub":
                if a.ndim >= 1 and a.shape[0] == num_seeds:
                    for i in range(num_seeds):
                        rows[i][k] = a[i].tolist()
                else:
                    for i in range(num_seeds):
                        rows[i][k] = a.tolist()
                continue
        for i in range(num_seeds):
            plain = v is None or isinstance(v, (str, int, float, bool, list, dict))
            rows[i][k] = v if plain else str(v)
    return rows


def _as_arrays(metrics: dict[str, Any]) -> dict[str, Any]:
    """Metrics read back from JSON: numeric lists become arrays again (leading seed axis)."""
    out = {}
    for k, v in metrics.items():
        if isinstance(v, list) and v and np.asarray(v).dtype.kind in "fiub":
            v = np.asarray(v)
        out[k] = v
    return out


def _is_scalar(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class RunLog:
    """Writer of one run directory. `log(step, metrics)` is the CLI's `progress_fn`; `finish()`
    writes summary.md and closes the TensorBoard writers."""

    native_metrics = True  # train() hands `log` the trainer's own metric dict, not Brax's keys

    def __init__(self, run_dir: str, *, num_seeds: int, seed: int = 0,
                 num_timesteps: int | None = None, command: str = "", quiet: bool = False,
                 tensorboard: bool = True, plots: bool = True, resumed: bool = False,
                 prefix: str = "[esac-train]",
                 saved_metrics: dict[int, dict[str, Any]] | None = None,
                 notes: Sequence[tuple[str, str]] = (), wandb: dict[str, Any] | None = None,
                 plot_every_s: float = 60.0):
        """`saved_metrics` ({checkpoint step: the epoch metrics it was saved with}) lets a resumed
        run rebuild rows that a kill cut off after their checkpoint; `notes` are extra
        (name, value) rows of the summary table; `wandb`, keywords of `wandb.init` (e.g.
        project, mode), turns on W&B logging: one run per seed, its config the config.json's
        config and cli (with that seed), grouped by the run directory's name. Drawing the plots
        takes seconds of the host's time, during which training waits: they are redrawn once
        `plot_every_s` seconds have passed since the last drawing (or since the start), and at
        `finish`."""
        self.run_dir, self.num_seeds, self.seed = run_dir, num_seeds, seed
        self.num_timesteps, self.command = num_timesteps, command
        self.quiet, self.resumed = quiet, resumed
        self.prefix, self.saved_metrics, self.notes = prefix, saved_metrics or {}, list(notes)
        self.metrics_path = os.path.join(run_dir, "metrics.jsonl")
        self.plots_dir = os.path.join(run_dir, "plots")
        self.summary_path = os.path.join(run_dir, "summary.md")
        os.makedirs(run_dir, exist_ok=True)
        # Earlier rows (a resumed run) so the curves and the summary cover the whole run; cut back
        # to the restored checkpoint when this process logs its first epoch (`reconcile`).
        from esac_mjx.plots import load_rows
        self.rows: list[dict[str, Any]] = load_rows(run_dir) if resumed else []
        self.reconciled = not resumed
        self.process_epochs: list[dict[str, Any]] = []  # this process's epochs: step, time, rate
        self.t0 = time.time()
        self._warned: set[str] = set()
        self.plots, self.plot_every_s = plots, plot_every_s
        self._drawn = (self.t0, len(self.rows))  # when, and with how many rows
        self._tensorboard_on = tensorboard
        self.writers: list[Any] | None = None
        self._wandb_init = wandb
        self.wandb_runs: list[Any] = []
        self.title = self._title()

    def _open_writers(self, purge_step: int | None = None) -> None:
        """TensorBoard writers, once. On resume, `purge_step` hides the events of the epochs
        being re-run (TensorBoard drops earlier events at steps >= it)."""
        if not self._tensorboard_on:
            return
        self._tensorboard_on = False
        try:
            from tensorboardX import SummaryWriter
            self.writers = [SummaryWriter(os.path.join(self.run_dir, "tb", f"seed_{self.seed + i}"),
                                          purge_step=purge_step) for i in range(self.num_seeds)]
        except Exception as e:  # noqa: BLE001 - never stop a run for its logs
            self._warn("tensorboard", f"TensorBoard logging off: {e!r}")

    def _open_wandb(self) -> None:
        if self._wandb_init is None:
            return
        kw, self._wandb_init = self._wandb_init, None
        try:
            import wandb
            record = self._config()
            base = {**record.get("config", {}), **record.get("cli", {}),
                    "run_dir": os.path.abspath(self.run_dir)}
            group = os.path.basename(os.path.abspath(self.run_dir))
            for i in range(self.num_seeds):
                s = self.seed + i
                # create_new: several live runs (one per seed), and a W&B run the caller may
                # hold in this process is neither finished nor taken over
                self.wandb_runs.append(wandb.init(**{
                    "dir": self.run_dir, "group": group, "config": {**base, "seed": s},
                    "name": group if self.num_seeds == 1 else f"{group}-seed_{s}",
                    "reinit": "create_new", **kw}))
        except Exception as e:  # noqa: BLE001
            self._warn("wandb", f"W&B logging off: {e!r}")

    # ---------------------------------------------------------------- helpers
    def _warn(self, what: str, msg: str) -> None:
        if what not in self._warned:  # once per kind, not once per epoch
            self._warned.add(what)
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
            print(f"{self.prefix} warning: {msg}", file=sys.stderr, flush=True)

    def _config(self) -> dict[str, Any]:
        try:
            with open(os.path.join(self.run_dir, "config.json")) as fh:
                cfg = json.load(fh)
            return cfg if isinstance(cfg, dict) else {}
        except (OSError, json.JSONDecodeError):
            return {}

    def _title(self) -> str:
        try:
            cli = self._config()["cli"]
            return f"{cli['env']} / {cli['preset']}"
        except (KeyError, TypeError):
            return os.path.basename(os.path.normpath(self.run_dir))

    # ---------------------------------------------------------------- per epoch
    def log(self, step: int, metrics: dict[str, Any]) -> None:
        if not self.reconciled and isinstance(metrics.get("epoch"), (int, np.integer)):
            self.reconcile(int(metrics["epoch"]))
        self._open_writers()
        now = time.time()
        self._append(int(step), metrics)
        rate = metrics.get("env_steps_per_s")
        self.process_epochs.append({"step": int(step), "time": now,
                                    "rate": float(rate) if rate is not None else float("nan")})
        if self.plots and now - self._drawn[0] >= self.plot_every_s:
            self.redraw()
        if not self.quiet:
            print(self.progress_line(int(step), metrics, now), flush=True)

    def _append(self, step: int, metrics: dict[str, Any]) -> None:
        rows = [{"seed": self.seed + i, **r}
                for i, r in enumerate(split_seeds(metrics, self.num_seeds))]
        try:
            with open(self.metrics_path, "a") as fh:
                fh.write("".join(json.dumps(r) + "\n" for r in rows))
        except OSError as e:  # name the file (a failed write() does not)
            raise OSError(e.errno, e.strerror, self.metrics_path) from e
        self.rows.extend(rows)
        self._tensorboard(step, rows)
        self._wandb(step, rows)

    def reconcile(self, epochs_done: int) -> None:
        """Make metrics.jsonl agree with the checkpoint of `epochs_done` epochs that the run
        resumed from: rows of later epochs (written before a kill, now re-run) are cut, and the
        rows of its last epoch, if a kill cut them off after the checkpoint was written, are
        rebuilt from the metrics saved in that checkpoint."""
        self.reconciled = True
        self.notes.insert(0, ("Resumed from",
                              f"checkpoint {epochs_done} (the epochs after it re-ran)"))
        kept = rundir.cut_rows(self.rows, epochs_done)
        last = [r for r in kept if r["epoch"] == epochs_done - 1]
        saved = self.saved_metrics.get(epochs_done)
        rebuild = epochs_done >= 1 and len(last) < self.num_seeds and saved is not None
        if rebuild:
            kept = [r for r in kept if r["epoch"] != epochs_done - 1]
        if rebuild or len(kept) != len(self.rows):
            rundir.write_text(self.metrics_path, "".join(json.dumps(r) + "\n" for r in kept))
            print(f"{self.prefix} metrics.jsonl cut back to the {epochs_done} epoch(s) of the "
                  f"checkpoint resumed from" + (" (its last epoch's rows rebuilt from it)"
                                                 if rebuild else ""), flush=True)
        self.rows = kept
        steps = [r.get("env_steps") for r in kept] + [saved.get("env_steps") if rebuild else None]
        steps = [int(s) for s in steps if isinstance(s, (int, float))]
        self._open_writers(purge_step=max(steps) + 1 if steps else None)
        if rebuild:
            self._append(int(saved["env_steps"]), _as_arrays(saved))

    def _tensorboard(self, step: int, rows: list[dict[str, Any]]) -> None:
        if not self.writers:
            return
        try:
            for w, r in zip(self.writers, rows):
                for k, v in r.items():
                    if k != "seed" and _is_scalar(v):
                        w.add_scalar(k, v, global_step=step)
                w.flush()
        except Exception as e:  # noqa: BLE001
            self._warn("tensorboard", f"TensorBoard write failed: {e!r}")

    def _wandb(self, step: int, rows: list[dict[str, Any]]) -> None:
        self._open_wandb()
        try:
            for run, r in zip(self.wandb_runs, rows):
                run.log({k: v for k, v in r.items() if k != "seed" and _is_scalar(v)}, step=step)
        except Exception as e:  # noqa: BLE001
            self._warn("wandb", f"W&B log failed: {e!r}")

    def redraw(self) -> list[str]:
        """plots/returns.png, diagnostics.png, throughput.png from every row so far."""
        self._drawn = (time.time(), len(self.rows))
        try:
            from esac_mjx import plots
            return plots.plot_run(self.rows, self.plots_dir, self.title)
        except Exception as e:  # noqa: BLE001 - a plot never stops training
            self._warn("plots", f"plotting failed ({e!r}); training goes on")
            return []

    def progress_line(self, step: int, metrics: dict[str, Any], now: float | None = None) -> str:
        now = time.time() if now is None else now
        total = self.num_timesteps or step
        frac = min(step / total, 1.0) if total else 1.0
        width = 20
        fill = int(round(frac * width))
        bar = "#" * fill + "-" * (width - fill)
        ret = np.asarray(metrics.get("eval_return_mean", np.nan), dtype=float)
        ret_s = f"eval return {ret.mean():9.2f}"
        if ret.size > 1:
            ret_s += f" ± {ret.std():.2f} (min {ret.min():.2f}, max {ret.max():.2f})"
        # ETA from the epochs of this process after its first (that one includes compilation).
        first = self.process_epochs[0]
        if len(self.process_epochs) >= 2 and step > first["step"] and now > first["time"]:
            eta = (total - step) * (now - first["time"]) / (step - first["step"])
        else:
            eta = float("nan") if step < total else 0.0
        rate = metrics.get("env_steps_per_s")
        rate_s = f"{float(rate):8.0f} env-steps/s  " if rate is not None else ""
        return (f"{self.prefix} [{bar}] {100 * frac:3.0f}%  step {step:>9d}/{total}  {ret_s}  "
                f"{rate_s}elapsed {_fmt_time(now - self.t0)}  ETA {_fmt_time(eta)}")

    # ---------------------------------------------------------------- end of run
    def summary(self, status: str = "finished") -> str:
        from esac_mjx.plots import mean_std, series

        steps, seeds, vals = series(self.rows, "eval_return_mean")
        lines = [f"# Run summary: {self.title}", "", f"Status: {status}.", ""]
        table: list[tuple[str, str]] = []
        if len(steps):
            mean, std = mean_std(vals)
            table.append(("Final eval return", f"{mean[-1]:.2f} ± {std[-1]:.2f} (mean ± std "
                          f"over {int(np.sum(np.isfinite(vals[-1])))} seed(s), env step "
                          f"{int(steps[-1])})"))
            table.append(("Final eval return per seed",
                          ", ".join(f"seed {s}: {v:.2f}" for s, v in zip(seeds, vals[-1]))))
            b = int(np.nanargmax(mean)) if np.isfinite(mean).any() else len(mean) - 1
            table.append(("Best epoch (by mean eval return)",
                          f"{b + 1} of {len(steps)} (env step {int(steps[b])}): "
                          f"{mean[b]:.2f} ± {std[b]:.2f}"))
        else:
            table.append(("Final eval return", "none (no epoch finished)"))
        wall = time.time() - self.t0
        table.append(("Wall time", _fmt_time(wall) + f" ({wall:.1f} s" +
                      ("; this invocation, resumed" if self.resumed else "") + ")"))
        rates = [e["rate"] for e in self.process_epochs]
        if len(rates) > 1:
            table.append(("Throughput", f"{np.nanmean(rates[1:]):.0f} env-steps/s per seed (mean "
                          f"over the {len(rates) - 1} epoch(s) after the first, which includes "
                          "compilation)"))
        elif rates:
            table.append(("Throughput", f"{rates[0]:.0f} env-steps/s per seed (one epoch, "
                          "compilation included)"))
        table += self.notes
        if self.command:
            table.append(("Command", f"`{self.command}`"))
        first = self._config().get("command")
        if self.resumed and first and first != self.command:
            table.append(("Started as", f"`{first}`"))
        cell = lambda v: v.replace("|", "\\|")  # noqa: E731 - a '|' would end the table cell
        lines += ["| | |", "|---|---|"] + [f"| {k} | {cell(v)} |" for k, v in table]
        wandb = (", `wandb/` (Weights & Biases; `wandb sync` uploads offline runs)"
                 if os.path.isdir(os.path.join(self.run_dir, "wandb")) else "")
        lines += ["", "Files: `config.json` (full config, versions, device), `metrics.jsonl` (one "
                  "row per epoch per seed), `tb/seed_<n>/` (`tensorboard --logdir "
                  + self.run_dir + f"`), `checkpoints/`, `plots/`{wandb}.", ""]
        for name in ("returns.png", "diagnostics.png", "throughput.png"):
            if os.path.exists(os.path.join(self.plots_dir, name)):
                lines.append(f"![{name[:-4]}](plots/{name})")
        return "\n".join(lines) + "\n"

    def finish(self, status: str = "finished") -> str:
        """Draw the plots (if rows came since the last drawing) and write summary.md (also after
        an error: `status` says so); close TensorBoard and W&B."""
        if self.plots and self._drawn[1] != len(self.rows):
            self.redraw()
        if self.writers:
            for w in self.writers:
                try:
                    w.close()
                except Exception:  # noqa: BLE001
                    pass
            self.writers = None
        for run in self.wandb_runs:
            try:
                run.finish(exit_code=0 if status == "finished" else 1)
            except Exception as e:  # noqa: BLE001
                self._warn("wandb", f"W&B finish failed: {e!r}")
        self.wandb_runs = []
        rundir.write_text(self.summary_path, self.summary(status))
        return self.summary_path
