"""What esac-train does with its run directory: refusals before anything is written (exit code 2,
one line; two from a real `python -m esac_mjx.cli` process), the lock (a real second process, a
real kill -9), --overwrite, corrupt checkpoints and lost metrics rows on --resume, and a real full
disk (a small tmpfs, where root may mount one). Runs that need no process of their own run in
this one, where they reuse the trainer this test worker built for TINY_RUN."""
from __future__ import annotations

import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import TINY_RUN

from esac_mjx import cli, rundir

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 900  # seconds any one subprocess may take (a cold compile on a busy 2-core machine)


def _env() -> dict[str, str]:
    path = os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path}


def _start(*args: str, cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "esac_mjx.cli", *args], cwd=cwd, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(p: subprocess.Popen) -> tuple[int, str, str]:
    try:
        out, err = p.communicate(timeout=LIMIT)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate(timeout=60)
        pytest.fail(f"subprocess ran past {LIMIT} s: {err[-2000:]}")
    return p.returncode, out, err


@pytest.fixture
def here(capfd, monkeypatch, tmp_path):
    """esac-train (or esac-eval) in this process, run from tmp_path (MuJoCo writes its log into
    the cwd): (exit code, stdout, stderr)."""
    monkeypatch.chdir(tmp_path)

    def run(*args: str, module: str = "esac_mjx.cli") -> tuple[int, str, str]:
        main = cli.eval_main if module == "eval" else cli.main
        capfd.readouterr()
        try:
            rc = main(list(args))
        except SystemExit as e:  # argparse's refusals
            rc = e.code
        out, err = capfd.readouterr()
        return rc, out, err

    return run


def _rows(d: Path) -> list[dict]:
    return [json.loads(l) for l in (d / "metrics.jsonl").read_text().splitlines()]


def _errors(err: str) -> list[str]:
    assert "Traceback" not in err and "Exception ignored" not in err, err[-3000:]
    return [l for l in err.splitlines() if "error:" in l]


def _copy(ref: Path, dst: Path) -> Path:
    shutil.copytree(ref, dst, ignore=shutil.ignore_patterns(rundir.LOCK_NAME))
    return dst


def _snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_refused_before_anything_is_written(tiny_run, tmp_path, here):
    run = _copy(tiny_run, tmp_path / "run")
    (tmp_path / "a_file").write_text("")
    before = _snapshot(run)
    cases = {  # name: (args, what the one error line must say)
        "reuse": (["--logdir", str(run), *TINY_RUN], ["--resume", "--overwrite", "not empty"]),
        "flags": (["--resume", str(run), "--seed", "5", "--lr", "1e-3"],
                  ["--seed 5 (the run has 0)", "--lr 0.001 (the run has 0.0003)"]),
        "steps": (["--resume", str(run), "--num-timesteps", "128"], ["learning-rate"]),
        "precision": (["--resume", str(run), "--precision", "float32"], ["--precision float32"]),
        "both": (["--resume", str(run), "--overwrite"], ["exclude each other"]),
        "proc": (["--logdir", "/proc/esac-x", *TINY_RUN], ["/proc/esac-x"]),
        "file": (["--logdir", str(tmp_path / "a_file" / "x"), *TINY_RUN], ["a_file"]),
        "prefix": (["--num-timestep", "64", "--logdir", str(tmp_path / "p")], ["--num-timestep"]),
        "invalid": (["--num-envs", "0", "--logdir", str(tmp_path / "never"), *TINY_RUN[:2]],
                    ["num_envs=0"]),
    }
    real = {"reuse", "prefix"}  # argparse's refusal and ours, from real processes
    procs = {k: _start(*a, "--no-render", cwd=tmp_path) for k, (a, _) in cases.items()
             if k in real}
    done = {k: here(*a, "--no-render") for k, (a, _) in cases.items()
            if k not in real}
    done.update({k: _finish(p) for k, p in procs.items()})
    for name, (rc, _, err) in done.items():
        assert rc == 2, (name, err[-2000:])
        lines = _errors(err)
        assert len(lines) == 1, (name, lines)
        for needle in cases[name][1]:
            assert needle in lines[0], (name, lines[0])
    assert _snapshot(run) == before  # nothing of the run was touched
    assert not (tmp_path / "never").exists() and not (tmp_path / "p").exists()
    assert not os.path.exists("/proc/esac-x")


def test_lock_refuses_a_second_process_and_survives_kill_9(tiny_run, tmp_path, here):
    run = _copy(tiny_run, tmp_path / "run")
    first = _start("--logdir", str(run), "--overwrite", "--seed", "1", "--no-render", *TINY_RUN,
                   cwd=tmp_path)
    deadline = time.time() + LIMIT
    try:  # wait until the first process holds the lock and has written its own config.json
        while time.time() < deadline and first.poll() is None:
            try:
                if json.loads((run / "config.json").read_text())["cli"]["seed"] == 1:
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.2)
        assert first.poll() is None, "the first run ended before it could be observed"
        rc, _, err = here("--logdir", str(run), "--overwrite", "--no-render", *TINY_RUN)
        assert rc == 2 and f"pid {first.pid}" in _errors(err)[0], err[-2000:]
        assert json.loads((run / "config.json").read_text())["cli"]["seed"] == 1  # not cleared
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=60)
    # The killed process's lock file is still there, but its flock died with it.
    assert (run / rundir.LOCK_NAME).exists()
    rc, _, err = here("--logdir", str(run), "--overwrite", "--seed", "1", "--no-render",
                       "--quiet", *TINY_RUN)
    assert rc == 0, err[-3000:]
    rows = _rows(run)  # only the new run's rows, all of its checkpoints saved
    assert (sorted((r["epoch"], r["seed"]) for r in rows)
            == [(e, s) for e in (0, 1) for s in (1, 2, 3, 4)])
    assert sorted(os.listdir(run / "checkpoints")) == ["1", "2"]
    meta = json.loads((run / "checkpoints" / "2" / "meta" / "metadata").read_text())
    assert meta["seed"] == 1 and "Skipping save" not in err


def _truncate_state(step_dir: Path) -> None:
    for f in (step_dir / "state").rglob("*"):
        if f.is_file() and f.parent.name == "d":
            with open(f, "r+b") as fh:
                fh.truncate(10)


def test_resume_past_a_corrupt_checkpoint_and_a_lost_row(tiny_run, tmp_path, here):
    ref_rows = _rows(tiny_run)
    # A truncated state file in the newest checkpoint (its rows were written: they must go).
    corrupt = _copy(tiny_run, tmp_path / "corrupt")
    _truncate_state(corrupt / "checkpoints" / "2")
    # Killed after checkpoint 1 was written, before its rows were: checkpoint 2 and every row gone.
    lost = _copy(tiny_run, tmp_path / "lost")
    shutil.rmtree(lost / "checkpoints" / "2")
    (lost / "metrics.jsonl").write_text("")
    # esac-eval on garbage meta in the newest checkpoint: skipped with one line.
    bad_meta = _copy(tiny_run, tmp_path / "bad_meta")
    (bad_meta / "checkpoints" / "2" / "meta" / "metadata").write_text("garbage")
    rc_c, out_c, err_c = here("--resume", str(corrupt), "--quiet", "--no-render")
    rc_l, out_l, err_l = here("--resume", str(lost), "--quiet", "--no-render")
    rc_e, out_e, err_e = here(str(bad_meta), "--episodes", "2", module="eval")

    assert rc_c == 0, err_c[-3000:]
    assert _errors(err_c) == []
    moved = [l for l in out_c.splitlines() if "moved it aside" in l]
    assert len(moved) == 1 and "checkpoint 2 is unreadable" in moved[0], out_c
    assert (corrupt / "checkpoints" / "corrupt-2" / "state").is_dir()
    assert sorted(d for d in os.listdir(corrupt / "checkpoints") if d.isdigit()) == ["1", "2"]
    assert (corrupt / "checkpoints" / "2" / "commit_success.txt").exists()  # re-run epoch saved

    assert rc_l == 0 and _errors(err_l) == [], err_l[-3000:]
    assert "rebuilt" in out_l
    for d in (corrupt, lost):  # no duplicate, no gap, and the numbers of the uninterrupted run
        rows = _rows(d)
        key = [(r["epoch"], r["seed"]) for r in rows]
        assert key == [(r["epoch"], r["seed"]) for r in ref_rows], (d.name, key)
        for a, b in zip(rows, ref_rows):
            for k in ("env_steps", "eval_return_mean", "critic_loss", "alpha"):
                assert a[k] == b[k], (d.name, k)
    # TensorBoard: the resumed writer purges the re-run epoch's old events.
    assert _purge_steps(corrupt / "tb" / "seed_0") == [ref_rows[0]["env_steps"] + 1]
    cfg = json.loads((corrupt / "config.json").read_text())
    assert cfg["resumes"][-1]["status"] == "finished" and "--quiet" in cfg["resumes"][-1]["changed"]
    assert "Changed on resume" in (corrupt / "summary.md").read_text()

    assert rc_e == 0 and _errors(err_e) == [], err_e[-3000:]
    skipped = [l for l in out_e.splitlines() if "skipping unreadable checkpoint 2" in l]
    assert len(skipped) == 1 and "checkpoint 1:" in out_e, out_e


def _purge_steps(tb_dir: Path) -> list[int]:
    """Steps of the SessionLog START events (tensorboardX's purge_step) in a TensorBoard dir."""
    import struct

    from tensorboardX.proto import event_pb2
    steps = []
    for f in sorted(tb_dir.iterdir()):
        data, i = f.read_bytes(), 0
        while i + 12 <= len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            ev = event_pb2.Event.FromString(data[i + 12:i + 12 + n])
            if ev.HasField("session_log") and ev.session_log.status == ev.session_log.START:
                steps.append(ev.step)
            i += 12 + n + 4
    return steps


@pytest.fixture
def small_disk(tmp_path):
    d = tmp_path / "disk"
    d.mkdir()
    try:
        p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", str(d)],
                           capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as e:
        pytest.skip(f"cannot mount a tmpfs: {e}")
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs (needs root): {p.stderr.strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], capture_output=True, timeout=60)


def test_full_disk_is_one_line_and_leaves_no_temp_files(small_disk, tmp_path, here):
    run = small_disk / "run"
    rc, out, err = here("--logdir", str(run), "--no-render", "--quiet", *TINY_RUN)
    assert rc == 1, (out[-2000:], err[-3000:])
    lines = _errors(err)
    assert len(lines) == 1 and "MiB free" in lines[0] and str(small_disk) in lines[0], lines
    assert "checkpoint" in lines[0]
    left = [str(p) for p in run.rglob("*")
            if p.name.endswith(".tmp") or "orbax-checkpoint-tmp" in p.name]
    assert left == []
    last = re.search(r"last good checkpoint is (\S+);", lines[0])
    if last:  # it is whole
        assert (Path(last.group(1)) / "commit_success.txt").exists(), lines[0]


def test_unit_lock_changes_and_rows(tiny_run, tmp_path):
    """In-process pieces: flock excludes a second holder and is released by closing; the
    execution-only flags of a resume are applied and recorded; rows cut to a checkpoint."""
    lock = rundir.Lock(str(tmp_path)).acquire()
    with pytest.raises(rundir.RunDirError, match=f"pid {os.getpid()}"):
        rundir.Lock(str(tmp_path)).acquire()
    lock.release()
    rundir.Lock(str(tmp_path)).acquire().release()
    mixed = tmp_path / "mixed"  # --overwrite deletes only what a run writes
    mixed.mkdir()
    (mixed / "config.json").write_text("{}")
    rundir.check_new(str(mixed), overwrite=True)
    (mixed / "thesis.tex").write_text("")
    with pytest.raises(rundir.RunDirError, match="thesis.tex"):
        rundir.check_new(str(mixed), overwrite=True)

    argv = ["--resume", str(tiny_run), "--chain-unroll", "2", "--quiet", "--seed", "0"]
    args = cli.build_parser().parse_args(argv)
    _, cfg, overrides, _, changed = cli._plan(args, argv)
    assert cfg.chain_unroll == 2 and overrides["chain_unroll"] == 2 and args.quiet
    assert changed == {"cfg_chain_unroll": (1, 2), "quiet": (None, True)}  # --seed 0: unchanged

    rows = [{"epoch": e, "seed": s} for e in range(3) for s in range(2)] + [{"seed": 0}]
    assert rundir.cut_rows(rows, 2) == rows[:4]
    assert rundir.disk_error(RuntimeError("x")) is None
    err = OSError(28, "No space left on device")
    try:
        raise ValueError("wrapped") from err
    except ValueError as e:
        assert rundir.disk_error(e) is err


def test_noise_of_an_abandoned_checkpoint_write_is_dropped():
    def record(exc: BaseException) -> logging.LogRecord:
        return logging.LogRecord("asyncio", logging.ERROR, __file__, 1,
                                 "Future exception was never retrieved", None,
                                 (type(exc), exc, None))
    drop = rundir._DropDiskErrors()
    pending = ValueError('NOT_FOUND: Error writing "x" at local file "/r/checkpoints/'
                         '2.orbax-checkpoint-tmp/state.orbax-checkpoint-tmp/d/1"')
    assert not drop.filter(record(pending))
    assert not drop.filter(record(OSError(28, "No space left on device")))
    assert drop.filter(record(ValueError("NOT_FOUND: /r/checkpoints/2/state")))  # a real error
