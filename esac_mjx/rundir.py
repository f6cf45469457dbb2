"""One run per directory: checks that run before anything is written, an exclusive lock held for
the life of the process, metrics rows cut back to the checkpoint a run resumes from, and the
one-line report of a full or unwritable disk.

The lock is `fcntl.flock` on RUN_DIR/.lock: the kernel drops it when the process ends however it
ends (kill -9 included), so a stale lock file never blocks a later run."""
from __future__ import annotations

import atexit
import contextlib
import errno
import fcntl
import glob
import io
import json
import logging
import os
import re
import shutil
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

LOCK_NAME = ".lock"
RUN_ENTRIES = ("config.json", "metrics.jsonl", "summary.md", "tb", "plots", "checkpoints",
               "wandb", "MUJOCO_LOG.TXT")
TMP_MARK = ".orbax-checkpoint-tmp"   # in the name of a checkpoint directory still being written
# Left behind by a write that a kill or a full disk cut short.
TEMP_PATTERNS = ("*.tmp", f"checkpoints/*{TMP_MARK}*", f"checkpoints/*/*{TMP_MARK}*")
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
    foreign = [e for e in found if not _run_entry(e)]
    if overwrite and foreign:  # --logdir ~ --overwrite must not empty a home directory
        raise RunDirError(f"--overwrite deletes only what a run writes, and --logdir {run_dir!r} "
                          f"holds other files too ({', '.join(foreign[:4])}); pick another "
                          "--logdir")
    if found and not overwrite:
        shown = ", ".join(found[:4]) + (", ..." if len(found) > 4 else "")
        raise RunDirError(f"--logdir {run_dir!r} is not empty ({shown}); continue that run with "
                          f"--resume {run_dir}, or start over with --overwrite (deletes it)")
    parent = os.path.abspath(run_dir)
    while not os.path.exists(parent):
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent) or not os.access(parent, os.W_OK | os.X_OK):
        raise RunDirError(f"--logdir {run_dir!r}: {parent!r} is not a writable directory")


def _run_entry(name: str) -> bool:
    """Whether `name` is something esac-train writes into a run directory."""
    return name in RUN_ENTRIES or name.startswith("rollout.") or name.endswith(".tmp")


class Lock:
    """Exclusive, non-blocking flock on RUN_DIR/.lock, held until `release()` or process exit."""

    def __init__(self, run_dir: str):
        self.path = os.path.join(run_dir, LOCK_NAME)
        self.fd: int | None = None

    def acquire(self) -> Lock:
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
    """Delete what a run wrote into `run_dir`, but the lock file (--overwrite, lock held)."""
    for e in filter(_run_entry, contents(run_dir)):
        p = os.path.join(run_dir, e)
        if os.path.isdir(p) and not os.path.islink(p):
            shutil.rmtree(p)
        else:
            os.remove(p)


def open_run_dir(run_dir: str, new: bool, overwrite: bool) -> Lock:
    """Create and lock the run directory (process 0): -> the held lock. A new run's must still
    be empty once locked, and --overwrite empties it then. RunDirError where it cannot be used;
    the OSError itself where the disk is full or read-only."""
    try:
        os.makedirs(run_dir, exist_ok=True)
        lock = Lock(run_dir).acquire()
    except OSError as e:
        if disk_error(e) is not None and e.errno != errno.EACCES:
            raise
        raise RunDirError(f"--logdir {run_dir!r}: cannot create the run directory there "
                          f"({e.strerror or e})") from None
    if new and contents(run_dir):
        if not overwrite:
            lock.release()
            raise RunDirError(f"--logdir {run_dir!r} was filled by another process meanwhile")
        clear(run_dir)
    return lock


def write_json(path: str, obj: Any) -> None:
    """Atomic JSON file (temporary file, then rename): a kill leaves the old or the new one."""
    write_text(path, json.dumps(obj, indent=1))


def write_text(path: str, text: str) -> None:
    tmp = path + ".tmp"
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        if isinstance(e, OSError) and e.filename in (None, tmp):
            raise OSError(e.errno, e.strerror, path) from e
        raise


def cut_rows(rows: list[dict[str, Any]], epochs_done: int) -> list[dict[str, Any]]:
    """The rows of epochs before `epochs_done` (0-based `epoch` field): those a checkpoint of
    `epochs_done` epochs agrees with."""
    return [r for r in rows if isinstance(r.get("epoch"), int) and r["epoch"] < epochs_done]


def remove_temp_files(run_dir: str, patience_s: float = 5.0) -> list[str]:
    """Delete what interrupted writes left in `run_dir`; returns the paths removed. A failed
    Orbax save's threads may still be creating files in its temporary directory for a moment:
    retried until none is left (at most `patience_s`)."""
    gone: list[str] = []
    deadline = time.monotonic() + patience_s
    while True:
        found = [p for pat in TEMP_PATTERNS
                 for p in glob.glob(os.path.join(glob.escape(run_dir), pat))]
        for p in found:
            with contextlib.suppress(OSError):
                shutil.rmtree(p) if os.path.isdir(p) else os.remove(p)
            if p not in gone:
                gone.append(p)
        if not found or time.monotonic() > deadline:
            return gone
        time.sleep(0.1)


def disk_error(e: BaseException) -> OSError | None:
    """The OSError of a full, read-only or unwritable disk behind `e` (its cause chain, or the
    text of a TensorStore error that wraps one), else None."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in _DISK_ERRNOS:
            return e
        text = str(e)
        if "No space left on device" in text or "os_error_code='28'" in text:
            # a TensorStore error: its text names the file it failed on
            m = re.search(r'Failed writing: "([^"]+)"|local file "([^"]+)"', text)
            return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC),
                           (m.group(1) or m.group(2)) if m else None)
        if isinstance(e, BaseExceptionGroup):  # noqa: F821 - py3.11 builtin
            for sub in e.exceptions:
                found = disk_error(sub)
                if found is not None:
                    return found
        e = e.__cause__ or e.__context__
    return None


def free_space(run_dir: str) -> str:
    try:
        return f"{shutil.disk_usage(run_dir).free / 2**20:.1f} MiB free"
    except OSError:
        return "free space unknown"


def disk_message(err: OSError, run_dir: str, last_checkpoint: str | None,
                 free: str | None = None) -> str:
    """One line: what could not be written, the free space there (`free`, measured before the
    temporary files went), the last good checkpoint."""
    # a checkpoint's file inside orbax's temporary directory: name the checkpoint
    path = re.sub(r"(\d+)" + re.escape(TMP_MARK) + ".*$", r"\1", str(err.filename or ""))
    where = f"cannot write {path!r}" if path else f"cannot write to {run_dir!r}"
    free = free or free_space(run_dir)
    last = (f"the last good checkpoint is {last_checkpoint}; free some space, then "
            f"esac-train --resume {run_dir}") if last_checkpoint else "no checkpoint was saved"
    return f"{where}: {err.strerror or err} ({free}); {last}"


def disk_failure(err: OSError, run_dir: str) -> str:
    """disk_message for a run that `err` stopped, once what its interrupted writes left is
    removed (now, and again at exit, after the writer threads stopped)."""
    free = free_space(run_dir)
    gone = remove_temp_files(run_dir)
    if err.filename is None:  # name the checkpoint whose temporary directory was left
        err = OSError(err.errno, err.strerror, next(
            (p for p in gone if p.endswith(TMP_MARK)), None))
    atexit.register(remove_temp_files, run_dir, 1.0)
    ckpt = os.path.join(run_dir, "checkpoints")
    steps = sorted(int(d) for d in os.listdir(ckpt) if d.isdigit()) if os.path.isdir(ckpt) else []
    last = os.path.abspath(os.path.join(ckpt, str(steps[-1]))) if steps else None
    return disk_message(err, run_dir, last, free)


# ---------------------------------------------------------------- noise of failed I/O
class _DropOrbax(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "orbax" not in record.pathname and "tensorstore" not in record.pathname


class _DropDiskErrors(logging.Filter):
    """asyncio's 'Future exception was never retrieved' of a write that hit a full disk, or of
    one that was still pending into the same checkpoint's temporary directory when that was
    removed after the failure (TensorStore: NOT_FOUND)."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return exc is None or (disk_error(exc) is None and TMP_MARK not in str(exc))


_FILTER = _DropOrbax()
_NOISE = ("RuntimeError: Event loop is closed", "No space left on device", "[Errno 28]")


class NoiseFilter(io.TextIOBase):
    """sys.stderr, less the tracebacks that TensorStore's threads print on their own after a
    failed write (their futures call back into an event loop Orbax has closed: 'RuntimeError:
    Event loop is closed', or the OSError of the full disk). Every other line passes at once; a
    traceback passes whole once its last line shows it is not one of those."""

    def __init__(self, stream: Any):
        self.stream, self._line, self._block = stream, "", []

    def write(self, s: str) -> int:
        self._line += s
        *lines, self._line = self._line.split("\n")
        for line in lines:
            self._feed(line + "\n")
        return len(s)

    def _feed(self, line: str) -> None:
        head = line.startswith(("Traceback (most recent call last)", "Exception ignored"))
        if not self._block and not head:
            self.stream.write(line)
            return
        self._block.append(line)
        if head or line[:1] in (" ", "\t", "\n") or line.startswith(("During handling",
                                                                      "The above exception")):
            return
        block, self._block = "".join(self._block), []  # its exception line: the block is whole
        if not any(n in line for n in _NOISE):
            self.stream.write(block)

    def flush(self) -> None:
        self.stream.flush()

    def close_block(self) -> None:
        if self._block or self._line:
            self.stream.write("".join(self._block) + self._line)
            self._block, self._line = [], ""
            self.stream.flush()

    def fileno(self) -> int:
        return self.stream.fileno()

    def isatty(self) -> bool:
        return self.stream.isatty()

    @property
    def encoding(self) -> str:  # type: ignore[override]
        return getattr(self.stream, "encoding", "utf-8")


def quiet_orbax() -> None:
    """Orbax reports a failed write or read through absl logging (a traceback per array) before
    raising; the caller turns the exception into one line, so those records are dropped."""
    logging.getLogger("absl").addFilter(_FILTER)


def quiet_disk_noise() -> None:
    """For a command line process: besides Orbax's records, drop what the threads of a write
    that hit a full disk print on their own (TensorStore's callbacks, asyncio's unretrieved
    futures, a writer thread's traceback), here and at exit; the command reports it in one line."""
    quiet_orbax()
    if getattr(threading.excepthook, "_esac_quiet", False):
        return
    logging.getLogger("asyncio").addFilter(_DropDiskErrors())
    if not isinstance(sys.stderr, NoiseFilter):
        sys.stderr = NoiseFilter(sys.stderr)
        atexit.register(sys.stderr.close_block)
    previous = threading.excepthook

    def hook(args: Any) -> None:
        if disk_error(args.exc_value) is None:
            previous(args)

    hook._esac_quiet = True  # type: ignore[attr-defined]
    threading.excepthook = hook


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
