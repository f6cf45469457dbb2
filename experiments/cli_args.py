"""The command-line flags that the benchmark and experiment scripts share, declared once.

    add_flags(p, env="ant", preset="esac_flow", num_envs=5, num_seeds=8, out="devices.jsonl")

adds `--env`, `--preset`, `--num-envs`, `--num-seeds` and `--out` with those defaults and the
one help text of each below; a default of None makes a flag required. Kept free of jax and
esac_mjx, so any script may import it before choosing its platform.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any


def csv(text: str) -> list[str]:
    """'ant, hopper,' -> ['ant', 'hopper']."""
    return [x.strip() for x in text.split(",") if x.strip()]


# name -> (type, help); the flag is --name with '_' as '-'
FLAGS: dict[str, tuple[Callable[[str], Any] | None, str]] = {
    "env": (str, "environment: an esac_mjx.envs name (ant, hopper, ...) or playground:NAME"),
    "envs": (csv, "comma-separated environment names"),
    "preset": (str, "an esac_mjx.presets name (esac_flow, esac_diffusion, sdac, sac, ...)"),
    "presets": (csv, "comma-separated preset names"),
    "num_envs": (int, "parallel envs per seed"),
    "num_seeds": (int, "seeds in one program (vmapped)"),
    "num_timesteps": (int, "env steps per seed"),
    "num_evals": (int, "epochs (one evaluation after each)"),
    "num_eval_envs": (int, "evaluation episodes per seed"),
    "episode_length": (int, "time limit in env steps"),
    "seed": (int, "first seed (the seeds are seed, seed+1, ...)"),
    "batch_size": (int, "replay minibatch size"),
    "updates_per_step": (int, "gradient updates per vectorised env step"),
    "compile_workers": (
        int,
        "threads compiling every program ahead of its timing (1: one at a time)",
    ),
    "checkpoint_dir": (
        str,
        "save each run after every epoch here; the same command again "
        "continues a run cut short from its last finished epoch",
    ),
    "out": (str, "JSONL file the rows are appended to"),
    "override": (
        None,
        "config field KEY=VALUE set in every run (repeatable; several fields in one "
        "flag separated by spaces; e.g. updates_per_step=4)",
    ),
}


def add_flags(p: argparse.ArgumentParser, **defaults: Any) -> None:
    """Adds each named shared flag with its default (None: required; override: a list)."""
    for name, default in defaults.items():
        if name not in FLAGS:
            raise KeyError(f"{name!r} is not a shared flag; known: {sorted(FLAGS)}")
        kind, doc = FLAGS[name]
        flag = "--" + name.replace("_", "-")
        if name == "override":
            p.add_argument(
                flag, action="append", default=list(default or []), metavar="KEY=VALUE", help=doc
            )
        elif name == "checkpoint_dir":
            p.add_argument(flag, default=default, help=doc)
        else:
            shown = ",".join(default) if isinstance(default, (list, tuple)) else default
            p.add_argument(
                flag,
                type=kind,
                default=default,
                required=default is None,
                help=doc if default is None else f"{doc} (default {shown})",
            )
