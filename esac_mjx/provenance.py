"""What a result row names about where it came from: the device and the code.

XLA compiles CPU programs for the host's own instruction set, so the same code on two different
CPUs need not agree bit for bit, while one host repeats its own runs exactly. A CPU row therefore
names the processor and its widest vector ISA, not only "cpu".
"""
from __future__ import annotations

import functools
import os
import platform
import subprocess

# Widest first: the first one the host has is the one XLA's CPU backend vectorises for.
_ISAS = ("avx512f", "avx2", "avx", "sve", "asimd")


def cpu_name(cpuinfo: str | None = None) -> str:
    """'cpu: <model>, <widest ISA>' from /proc/cpuinfo's text (read here when not given), or
    'cpu: <platform.processor()>' where there is none (not Linux)."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo") as f:
                cpuinfo = f.read()
        except OSError:
            cpuinfo = ""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if sep:
            fields.setdefault(key.strip().lower(), value.strip())
    model = fields.get("model name") or platform.processor() or platform.machine() or "unknown"
    flags = set((fields.get("flags") or fields.get("features") or "").split())
    isa = next((i for i in _ISAS if i in flags), None)
    return f"cpu: {model}" + (f", {isa}" if isa else "")


def device_name() -> str:
    """The first JAX device's kind (e.g. 'NVIDIA H100 80GB HBM3'); on CPU, `cpu_name()`."""
    import jax  # here, not at import: the command-line tools check their flags before jax loads

    d = jax.devices()[0]
    return cpu_name() if d.platform == "cpu" else str(d.device_kind)


@functools.cache  # one git call per process
def code_commit() -> str:
    """The code's commit: ESAC_MJX_COMMIT where set (a copy of the tree without, or with stale,
    git metadata), else `git_commit` of the package's checkout."""
    if os.environ.get("ESAC_MJX_COMMIT"):
        return os.environ["ESAC_MJX_COMMIT"]
    return git_commit(os.path.dirname(os.path.abspath(__file__)))


def git_commit(path: str) -> str:
    """git's short HEAD at `path`, with '-dirty' when tracked files differ from it (the numbers
    then come from code no commit holds), or '' outside a git checkout."""
    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", "-C", path, *args], capture_output=True, text=True,
                              timeout=10)
    try:
        head = git("rev-parse", "--short", "HEAD")
        if head.returncode != 0:
            return ""
        dirty = git("status", "--porcelain", "--untracked-files=no").stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""
    return head.stdout.strip() + ("-dirty" if dirty else "")
