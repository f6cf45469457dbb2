"""The one way benchmark scripts write a result row (kept free of jax so any script may import it)."""
from __future__ import annotations

import json
from typing import Any


def emit_row(path: str, row: dict[str, Any]) -> None:
    """Print one result row and append it to the JSONL at `path` at once, so a run cut short
    keeps every row it finished."""
    print(json.dumps(row), flush=True)
    with open(path, "a") as fh:
        fh.write(json.dumps(row) + "\n")
