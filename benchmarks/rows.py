"""The one way benchmark scripts write a result row, an error row, and compile ahead in threads
(kept free of jax so any script may import it)."""
from __future__ import annotations

import json
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from esac_mjx.provenance import code_commit


def emit_row(path: str, row: dict[str, Any]) -> None:
    """Print one result row and append it to the JSONL at `path` at once, so a run cut short
    keeps every row it finished. A row without a `commit` gets the code's."""
    row = {**row, "commit": row.get("commit") or code_commit()}
    print(json.dumps(row), flush=True)
    with open(path, "a") as fh:
        fh.write(json.dumps(row) + "\n")


def error_row(e: BaseException) -> dict[str, str]:
    """The row of a measurement that raised: the benchmark records it and goes on."""
    return {"error": f"{type(e).__name__}: {e}"[:300]}


def run_concurrently(thunks: dict[Any, Callable[[], Any]], workers: int) -> dict[Any, Any]:
    """key -> thunk() for every thunk, run in `workers` threads (XLA releases the GIL while it
    compiles), or the exception it raised. For compiling ahead of timing: time nothing meanwhile,
    as XLA's GPU autotuner runs kernels on the device while it compiles."""
    def outcome(job) -> Any:
        try:
            return job.result()
        except Exception as e:
            return e

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        jobs = {k: pool.submit(f) for k, f in thunks.items()}
        return {k: outcome(j) for k, j in jobs.items()}
