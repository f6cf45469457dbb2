"""What `esac-train --resume` may change: flags that change how a run is executed or reported
(EXECUTION_FLAGS, and the config's EXECUTION_ONLY fields) are applied and recorded; any other flag
that differs from the run is refused, naming each one."""
from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from typing import Any

from esac_mjx.config import EXECUTION_ONLY

EXECUTION_FLAGS = ("quiet", "no_render", "no_checkpoint", "wandb", "wandb_project", "wandb_mode",
                   "distributed", "coordinator", "num_processes", "process_id")


class ResumeError(ValueError):
    """A --resume that would change the run: the message lists the flags."""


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
    ResumeError listing every one that may not change (all but EXECUTION_FLAGS and the config's
    EXECUTION_ONLY fields)."""
    changed, refused = {}, []
    for dest in sorted(given - {"resume"}):
        new = getattr(args, dest)
        if dest == "logdir":
            if os.path.abspath(new) != os.path.abspath(args.resume):
                refused.append(f"--logdir {new} (the run is {args.resume})")
            continue
        if dest == "overwrite":
            if new:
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
        raise ResumeError(f"--resume continues a run as it was started, and these flags differ "
                          f"from it: {', '.join(refused)}{why}. Only {allowed} may change on "
                          "resume; start a new run for the others (another --logdir, or "
                          "--overwrite)")
    return changed


def switch(dest: str, on: bool) -> str:
    """How the command line spells a --x/--no-x flag set to `on` (no_x dests: --no-x is True)."""
    name = flag(dest)[2:]
    if name.startswith("no-"):
        name, on = name[3:], not on
    return f"--{name}" if on else f"--no-{name}"


def describe_changes(changed: dict[str, tuple[Any, Any]]) -> str:
    return ", ".join(f"{flag(d)} {plain(o)} -> {plain(n)}" if not isinstance(n, bool) or
                     d.startswith("cfg_") else switch(d, n) for d, (o, n) in changed.items()
                     ) or "none"
