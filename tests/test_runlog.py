"""The run directory of one tiny CLI run (shared by every test here): metrics.jsonl, TensorBoard,
plots, summary.md; then esac-plot over two runs and esac-eval on the saved policy."""
from __future__ import annotations

import json
import os
import re
import shutil

import numpy as np
import pytest

from esac_mjx import cli, plots, runlog


@pytest.fixture(scope="module")
def run(tiny_run):
    return tiny_run


def _png(path) -> bool:
    return path.read_bytes()[:4] == b"\x89PNG"


def test_run_dir_outputs(run, capsys):
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["cli"]["num_seeds"] == 4 and cfg["command"].startswith("esac-train --logdir")
    assert cfg["config"]["hidden"] == [16, 16]
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert (sorted((r["epoch"], r["seed"]) for r in rows)
            == [(e, s) for e in (0, 1) for s in range(4)])
    assert all(isinstance(r["eval_return_mean"], float) and r["nonfinite"] == [] for r in rows)
    assert rows[-1]["env_steps"] == 64 and "tide_rho" in rows[-1]
    assert 0 < rows[-1]["diag_head_cosine"] <= 1 and rows[-1]["diag_critic_distance_ratio"] > 0
    assert os.path.isdir(run / "checkpoints")
    # the final policy's rollout, rendered at the end (video, GIF, or the HTML fallback without GL)
    assert any(f.startswith("rollout.") for f in os.listdir(run)), os.listdir(run)
    for s in range(4):
        assert any(f.startswith("events.out.tfevents")
                   for f in os.listdir(run / "tb" / f"seed_{s}"))
    for name in ("returns.png", "diagnostics.png", "throughput.png"):
        assert _png(run / "plots" / name), name
    summary = (run / "summary.md").read_text()
    assert "Final eval return" in summary and "Best epoch" in summary and "Throughput" in summary
    assert "esac-train --logdir" in summary
    final = np.asarray([r["eval_return_mean"] for r in rows if r["epoch"] == 1])
    assert f"{final.mean():.2f} ± {final.std():.2f}" in summary


def test_tensorboard_scalars(run):
    d = run / "tb" / "seed_1"
    data = b"".join((d / f).read_bytes() for f in os.listdir(d))
    # Scalar tags are stored verbatim in the event protos.
    assert b"eval_return_mean" in data and b"diag_head_cosine" in data and b"tide_rho" in data


def test_esac_plot_two_runs(run, tmp_path, capsys):
    other = tmp_path / "other"
    shutil.copytree(run, other, ignore=shutil.ignore_patterns("checkpoints", "tb"))
    cfg = json.loads((other / "config.json").read_text())
    cfg["cli"]["preset"] = "sac"
    (other / "config.json").write_text(json.dumps(cfg))
    out = tmp_path / "cmp.png"
    assert plots.main([str(run), str(other), "--out", str(out)]) == 0
    assert _png(out) and "cmp.png" in capsys.readouterr().out
    assert plots.run_label(str(other)) == "point_mass_jax/sac"
    assert plots.main([str(tmp_path / "missing"), "--out", str(out)]) == 2


def test_esac_eval(run, capsys):
    assert cli.eval_main([str(run), "--episodes", "3", "--seed-index", "1"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"return -?\d+\.\d+ ± \d+\.\d+", out), out
    assert cli.eval_main([str(run), "--seed-index", "5"]) == 2


def test_plotting_never_crashes_training(tmp_path, monkeypatch):
    log = runlog.RunLog(str(tmp_path / "r"), num_seeds=1, num_timesteps=10, tensorboard=False,
                        quiet=True, plot_every_s=0)
    monkeypatch.setattr(plots, "plot_run", lambda *a, **k: 1 / 0)
    with pytest.warns(RuntimeWarning, match="plotting failed"):
        log.log(10, {"env_steps": 10, "epoch": 0, "eval_return_mean": np.array([1.0]),
                     "env_steps_per_s": 5.0})
    assert "1.00 ± 0.00" in open(log.finish()).read()


def test_plots_redrawn_at_most_every_plot_every_s_and_at_finish(tmp_path, monkeypatch):
    drawn, clock = [], [1000.0]
    monkeypatch.setattr(plots, "plot_run", lambda rows, *a, **k: drawn.append(len(rows)) or [])
    monkeypatch.setattr(runlog.time, "time", lambda: clock[0])
    log = runlog.RunLog(str(tmp_path / "r"), num_seeds=1, num_timesteps=40, tensorboard=False,
                        quiet=True, plot_every_s=60)
    for t, epoch, want in ((1010, 0, []), (1061, 1, [2]), (1070, 2, [2]), (1150, 3, [2, 4])):
        clock[0] = t
        log.log(10 * (epoch + 1), {"env_steps": 10 * (epoch + 1), "epoch": epoch,
                                   "eval_return_mean": np.array([1.0]), "env_steps_per_s": 5.0})
        assert drawn == want, (t, drawn)
    log.finish()
    assert drawn == [2, 4]  # nothing new since the last drawing
    log = runlog.RunLog(str(tmp_path / "s"), num_seeds=1, num_timesteps=10, tensorboard=False,
                        quiet=True)
    log.log(10, {"env_steps": 10, "epoch": 0, "eval_return_mean": np.array([1.0])})
    log.finish()
    assert drawn == [2, 4, 1]  # a run shorter than plot_every_s: drawn once, at the end


def test_split_seeds_and_progress_line(tmp_path):
    m = {"a": np.array([1.0, 2.0]), "n": np.int64(3), "names": ["x", "y"], "none": None,
         "vec": np.zeros((2, 3))}
    rows = runlog.split_seeds(m, 2)
    assert rows[1] == {"a": 2.0, "n": 3, "names": ["x", "y"], "none": None, "vec": [0.0, 0.0, 0.0]}
    log = runlog.RunLog(str(tmp_path), num_seeds=2, num_timesteps=100, tensorboard=False,
                        plots=False)
    log.process_epochs = [{"step": 50, "time": 0.0, "rate": 1.0},
                          {"step": 75, "time": 10.0, "rate": 1.0}]
    line = log.progress_line(75, {"eval_return_mean": np.array([1.0, 3.0]),
                                  "env_steps_per_s": 9.0}, now=10.0)
    assert "75%" in line and "2.00 ± 1.00" in line and "ETA 0:10" in line
