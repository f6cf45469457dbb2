"""One run per directory: checks that run before anything is written, an exclusive lock held for
the life of the process, metrics rows cut back to the checkpoint a run resumes from, and the
one-line report of a full or unwritable disk.

The lock is `fcntl.flock` on RUN_DIR/.lock: the kernel drops it when the process ends however it
ends (kill -9 included), so a stale lock file never blocks a later run."""
from __future__ import annotations

import argparse
import contextlib
import errno
import fcntl
import glob
import io
import json
import logging
import os
import shutil
import socket
import sys
import threading
from typing import Any, Callable, Iterator, Sequence

from esac_mjx.config import EXECUTION_ONLY

LOCK_NAME = ".lock"
# Flags that change how a run is executed or reported, never what it computes: --resume may change
# them (with the config's EXECUTION_ONLY fields).
EXECUTION_FLAGS = ("quiet", "no_render", "no_checkpoint", "distributed", "coordinator",
                   "num_processes", "process_id")
# Left behind by a write that a kill or a full disk cut short.
TEMP_PATTERNS = ("*.tmp", "checkpoints/*.orbax-checkpoint-tmp*",
                 "checkpoints/*/*.orbax-checkpoint-tmp*")
_DISK_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO}


class RunDirError(Exception):
    """A run directory that cannot be used as asked: the message is one line for the user."""


def contents(run_dir: str) -> list[str]:
    """Entries of `run_dir` other than the lock file ([] when it does not exist)."""
    if not os.path.isdir(run_dir):
        return []
    return sorted(e for e in os.listdir(run_dir) if e != LOCK_NAME)


def check_new(run_dir: str, overwrite: bool) -> None:
    """Refuse `run_dir` for a new run unless it is absent or empty (or `overwrite`), before
    anything is created: a file in its place, or an ancestor that is not a writable directory."""
    if os.path.exists(run_dir) and not os.path.isdir(run_dir):
        raise RunDirError(f"--logdir {run_dir!r} exists and is not a directory")
    found = contents(run_dir)
    if found and not overwrite:
        shown = ", ".join(found[:4]) + (", ..." if len(found) > 4 else "")
        raise RunDirError(f"--logdir {run_dir!r} is not empty ({shown}); continue that run with "
                          f"--resume {run_dir}, or start over with --overwrite (deletes it)")
    parent = os.path.abspath(run_dir)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent) or not os.access(parent, os.W_OK | os.X_OK):
        raise RunDirError(f"--logdir {run_dir!r}: {parent!r} is not a writable directory")


class Lock:
    """Exclusive, non-blocking flock on RUN_DIR/.lock, held until `release()` or process exit."""

    def __init__(self, run_dir: str):
        self.path = os.path.join(run_dir, LOCK_NAME)
        self.fd: int | None = None

    def acquire(self) -> "Lock":
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise RunDirError(f"{os.path.dirname(self.path)!r} is in use by another live "
                                  f"esac-train process ({holder}); wait for it to end or stop "
                                  "it first") from None
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing drops the flock; the file itself may stay
            self.fd = None


def clear(run_dir: str) -> None:
    """Delete everything in `run_dir` but the lock file (--overwrite, lock held)."""
    for e in contents(run_dir):
        p = os.path.join(run_dir, e)
        if os.path.isdir(p) and not os.path.islink(p):
            shutil.rmtree(p)
        else:
            os.remove(p)


def write_json(path: str, obj: Any) -> None:
    """Atomic JSON file (temporary file, then rename): a kill leaves the old or the new one."""
    write_text(path, json.dumps(obj, indent=1))


def write_text(path: str, text: str) -> None:
    tmp = path + ".tmp"
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def cut_rows(rows: list[dict[str, Any]], epochs_done: int) -> list[dict[str, Any]]:
    """The rows of epochs before `epochs_done` (0-based `epoch` field): those a checkpoint of
    `epochs_done` epochs agrees with."""
    return [r for r in rows if isinstance(r.get("epoch"), int) and r["epoch"] < epochs_done]


def remove_temp_files(run_dir: str) -> list[str]:
    """Delete what interrupted writes left in `run_dir`; returns the paths removed."""
    gone = []
    for pat in TEMP_PATTERNS:
        for p in glob.glob(os.path.join(glob.escape(run_dir), pat)):
            with contextlib.suppress(OSError):
                shutil.rmtree(p) if os.path.isdir(p) else os.remove(p)
                gone.append(p)
    return gone


def disk_error(e: BaseException) -> OSError | None:
    """The OSError of a full, read-only or unwritable disk behind `e` (its cause chain, or the
    text of a TensorStore error that wraps one), else None."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in _DISK_ERRNOS:
            return e
        text = str(e)
        if "No space left on device" in text or "errno=28" in text.replace(" ", ""):
            return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        if isinstance(e, BaseExceptionGroup):  # noqa: F821 - py3.11 builtin
            for sub in e.exceptions:
                found = disk_error(sub)
                if found is not None:
                    return found
        e = e.__cause__ or e.__context__
    return None


def disk_message(err: OSError, run_dir: str, last_checkpoint: str | None) -> str:
    """One line: what could not be written, the free space there, the last good checkpoint."""
    path = err.filename or run_dir
    try:
        free = f"{shutil.disk_usage(run_dir).free / 2**20:.1f} MiB free"
    except OSError:
        free = "free space unknown"
    last = (f"the last good checkpoint is {last_checkpoint}; free some space, then "
            f"esac-train --resume {run_dir}") if last_checkpoint else "no checkpoint was saved"
    return f"cannot write {path!r}: {err.strerror or err} ({free}); {last}"


# ---------------------------------------------------------------- --resume with other flags
def given_flags(p: argparse.ArgumentParser, argv: Sequence[str]) -> set[str]:
    """The dests that `argv` names (not left at their defaults); `p` is changed for it."""
    for a in p._actions:
        a.default = argparse.SUPPRESS
    return set(vars(p.parse_args(argv)))


def flag(dest: str) -> str:
    return "--" + (dest[4:] if dest.startswith("cfg_") else dest).replace("_", "-")


def plain(v: Any) -> Any:
    return json.loads(json.dumps(v))  # tuples as lists, as config.json holds them


def resume_changes(args: argparse.Namespace, given: set[str], saved: dict[str, Any]
                   ) -> dict[str, tuple[Any, Any]]:
    """{dest: (run's value, new value)} of the flags given with --resume that change something;
    RunDirError listing every one that may not change (all but EXECUTION_FLAGS and the config's
    EXECUTION_ONLY fields)."""
    changed, refused = {}, []
    for dest in sorted(given - {"resume"}):
        new = getattr(args, dest)
        if dest == "logdir":
            if os.path.abspath(new) != os.path.abspath(args.resume):
                refused.append(f"--logdir {new} (the run is {args.resume})")
            continue
        if dest == "overwrite":
            refused.append("--overwrite (it would delete the run being resumed)")
            continue
        if dest.startswith("cfg_"):
            old, ok = saved["config"].get(dest[4:]), dest[4:] in EXECUTION_ONLY
        else:
            old, ok = saved["cli"].get(dest), dest in EXECUTION_FLAGS
        if plain(new) == plain(old) and (old is not None or not ok):
            continue
        if ok:
            changed[dest] = (old, new)
        else:
            refused.append(f"{flag(dest)} {plain(new)} (the run has {plain(old)})")
    if refused:
        why = ("; --num-timesteps cannot grow or shrink: the learning-rate decay (lr to lr_final "
               "over all updates), the replay capacity and the epoch length follow from it, so "
               "the steps already taken would not be those of the new length"
               if "num_timesteps" in given and any(r.startswith("--num-timesteps") for r in refused)
               else "")
        allowed = ", ".join([flag(d) for d in EXECUTION_FLAGS] + [flag("cfg_" + f)
                                                                   for f in EXECUTION_ONLY])
        raise RunDirError(f"--resume continues a run as it was started, and these flags differ "
                          f"from it: {', '.join(refused)}{why}. Only {allowed} may change on "
                          "resume; start a new run for the others (another --logdir, or "
                          "--overwrite)")
    return changed


def describe_changes(changed: dict[str, tuple[Any, Any]]) -> str:
    return ", ".join(f"{flag(d)} {plain(o)} -> {plain(n)}" if not isinstance(n, bool) or
                     d.startswith("cfg_") else flag(d) for d, (o, n) in changed.items()) or "none"


# ---------------------------------------------------------------- noise of failed I/O
class _DropOrbax(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "orbax" not in record.pathname and "tensorstore" not in record.pathname


_FILTER = _DropOrbax()


def quiet_orbax() -> None:
    """Orbax reports a failed write or read through absl logging (a traceback per array) before
    raising; the caller turns the exception into one line, so those records are dropped."""
    logging.getLogger("absl").addFilter(_FILTER)


@contextlib.contextmanager
def quiet_failures() -> Iterator[None]:
    """Silence what a failed TensorStore read or write prints on its own: 'Exception ignored'
    (unraisable exceptions of its futures), uncaught exceptions of Orbax's threads, and Orbax's
    log records. The exception the caller gets is untouched."""
    quiet_orbax()
    old_unraisable, old_thread = sys.unraisablehook, threading.excepthook
    sys.unraisablehook = lambda *_: None
    threading.excepthook = lambda *_: None
    old_stderr = sys.stderr
    sys.stderr = io.StringIO()
    try:
        yield
    finally:
        sys.stderr = old_stderr
        sys.unraisablehook, threading.excepthook = old_unraisable, old_thread


def quietly(fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
    with quiet_failures():
        return fn(*args, **kw)
