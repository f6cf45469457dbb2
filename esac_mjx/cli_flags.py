"""The parser pieces of `esac-train`: help that states each default once, `--x/--no-x` flags, the
config-field flags and their help (ESACConfig's default and the presets that set another), the
W&B flags, and reading a saved config.json for `--config FILE` (a new run from a saved one)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
from typing import Any

from esac_mjx import presets
from esac_mjx.config import ESACConfig, field_docs, without_retired

WANDB_MODES = ("offline", "online", "disabled")
# config.json's "cli": the esac-train arguments that, with the config, define a run.
CLI_RECORD = {"env": str, "preset": str, "num_timesteps": int, "num_envs": int,
              "episode_length": int, "num_seeds": int, "seed": int, "num_evals": int,
              "num_eval_envs": int, "no_checkpoint": bool}


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's "(default: ...)" only where the help text states none, never "None" (a flag
    whose default is derived, or the preset's), and on/off for --x/--no-x pairs."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "(default" in text or action.default in (None, argparse.SUPPRESS):
            return text
        if isinstance(action, argparse.BooleanOptionalAction):
            on = bool(action.default) != isinstance(action, NegatedFlag)
            return f"{text} (default: {'on' if on else 'off'})"
        return super()._get_help_string(action)


class NegatedFlag(argparse.BooleanOptionalAction):
    """`--x/--no-x` stored as `no_x` (True for --no-x): the name that config.json's "cli" and
    the --resume rules have always used for these flags."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        if option_string in self.option_strings:
            setattr(namespace, self.dest, option_string.startswith("--no-"))


def _shown(v: Any) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if isinstance(v, tuple):
        return ",".join(map(str, v))  # as the flag takes it
    return str(v)


def field_help(docs: dict[str, str]) -> dict[str, str]:
    """{field: its doc, ESACConfig's default and each preset that sets another value}."""
    base = ESACConfig()
    configs = {n: presets.get(n) for n in presets.names()}
    out = {}
    for f in dataclasses.fields(ESACConfig):
        d = getattr(base, f.name)
        others = [f"{n} {_shown(getattr(c, f.name))}" for n, c in configs.items()
                  if getattr(c, f.name) != d]
        where = f"; {', '.join(others)}" if others else ""
        out[f.name] = f"{docs[f.name]} (default: {_shown(d)}{where})".replace("%", "%%")
    return out


def _parse_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(x) for x in text.replace("x", ",").split(",") if x.strip())


def add_config_fields(p: argparse.ArgumentParser) -> None:
    """A flag per ESACConfig field (--num-heads for num_heads, --x/--no-x for booleans), stored
    as cfg_<field>; None where not given, so the preset's (or --config's) value stands."""
    g = p.add_argument_group("config fields (override the preset; each shows ESACConfig's "
                             "default, then the presets that set another value)")
    helps = field_help(field_docs())
    for f in dataclasses.fields(ESACConfig):
        d = f.default
        kind: dict[str, Any] = {"action": argparse.BooleanOptionalAction}
        if not isinstance(d, bool):
            kind = {"type": _parse_tuple if isinstance(d, tuple) else type(d),
                    "metavar": f.name.upper()}
        g.add_argument("--" + f.name.replace("_", "-"), dest="cfg_" + f.name, default=None,
                       help=helps[f.name], **kind)


def add_wandb_flags(p: argparse.ArgumentParser) -> None:
    w = p.add_argument_group("Weights & Biases (pip install 'esac-mjx[wandb]')")
    w.add_argument("--wandb", action=argparse.BooleanOptionalAction, default=False,
                   help="also log each epoch's scalars to W&B, with the keys and steps of "
                        "metrics.jsonl and TensorBoard: one W&B run per seed, grouped by the run "
                        "directory's name, files under RUN_DIR/wandb/")
    w.add_argument("--wandb-project", default=None, help="W&B project (default: esac-mjx)")
    w.add_argument("--wandb-mode", default=None, choices=WANDB_MODES,
                   help="W&B mode (default: $WANDB_MODE, else offline: nothing leaves the "
                        "machine until `wandb sync RUN_DIR/wandb/offline-run-*`)")


def _field_value(name: str, value: Any, default: Any) -> Any:
    """`value` of config.json for the field whose default is `default`, in the field's type;
    ValueError naming the field, its value and the type it needs."""
    if isinstance(default, bool):
        ok, kind = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        ok, kind = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif isinstance(default, float):
        ok, kind = isinstance(value, (int, float)) and not isinstance(value, bool), "a number"
        value = float(value) if ok else value
    elif isinstance(default, tuple):
        ok = isinstance(value, (list, tuple)) and all(
            isinstance(h, int) and not isinstance(h, bool) for h in value)
        kind, value = "a list of integers", tuple(value) if ok else value
    else:
        ok, kind = isinstance(value, str), "a string"
    if not ok:
        raise ValueError(f"{name}={value!r} is not {kind}")
    return value


def read_config_file(path: str) -> dict[str, Any]:
    """A saved config.json (or the one in run directory `path`), checked: {"cli": {...},
    "config": {...}, "overrides": {...}} with known names and values of the right types.
    ValueError with one line naming what is wrong."""
    file = os.path.join(path, "config.json") if os.path.isdir(path) else path
    try:
        with open(file) as fh:
            saved = json.load(fh)
    except FileNotFoundError:
        raise ValueError(f"--config {path!r}: no such file") from None
    except (OSError, ValueError) as e:
        raise ValueError(f"--config {path!r} is not a readable JSON file ({e})") from None
    if not (isinstance(saved, dict) and isinstance(saved.get("cli"), dict)
            and isinstance(saved.get("config"), dict)):
        raise ValueError(f"--config {path!r} is not a config.json that esac-train writes (it "
                         "needs a \"cli\" and a \"config\" object)")
    defaults = {f.name: f.default for f in dataclasses.fields(ESACConfig)}
    out: dict[str, Any] = {"cli": {}, "config": {}, "overrides": {}}
    for part, known in (("cli", CLI_RECORD), ("config", defaults), ("overrides", defaults)):
        entries = saved.get(part) or {}
        if not isinstance(entries, dict):
            raise ValueError(f"--config {path!r}: \"{part}\" is not an object")
        if part != "cli":
            entries = without_retired(entries)
        unknown = sorted(set(entries) - set(known))
        if unknown:
            raise ValueError(f"--config {path!r}: unknown \"{part}\" entries {unknown}; known: "
                             f"{sorted(known)}")
        for k, v in entries.items():
            if part == "cli" and k == "episode_length" and v is None:
                continue  # derived from the env, as without --episode-length
            try:
                out[part][k] = _field_value(k, v, CLI_RECORD[k]() if part == "cli"
                                            else defaults[k])
            except ValueError as e:
                raise ValueError(f"--config {path!r}: \"{part}\": {e}") from None
    return out


def config_overrides(saved: dict[str, Any], preset: str) -> dict[str, Any]:
    """The overrides of `preset` that rebuild a saved run's config: under its own preset, every
    field where its config differs from the preset (so the run repeats exactly even where the
    preset has changed since); under another preset, the saved run's own overrides."""
    if preset != saved["cli"].get("preset"):
        return dict(saved["overrides"])
    base = presets.get(preset)
    return {k: v for k, v in saved["config"].items() if getattr(base, k) != v}


def apply_config_file(args: argparse.Namespace, given: set[str]) -> dict[str, Any]:
    """--config FILE: the saved run's arguments into `args` where they are not in `given` (the
    dests the command line names); -> the config overrides that rebuild its config (the flags
    given beside --config go on top)."""
    saved = read_config_file(args.config)
    for k, v in saved["cli"].items():
        if k not in given:
            setattr(args, k, v)
    return config_overrides(saved, args.preset)


def check_wandb(args: argparse.Namespace) -> None:
    """ValueError where the W&B flags cannot work: given without --wandb, or no wandb package."""
    if not args.wandb:
        if args.wandb_project is not None or args.wandb_mode is not None:
            raise ValueError("--wandb-project and --wandb-mode need --wandb")
        return
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise ValueError("--wandb needs the wandb package, which is not installed: pip install "
                         "'esac-mjx[wandb]' (or leave --wandb out)") from None


def wandb_init(args: argparse.Namespace) -> dict[str, Any] | None:
    """RunLog's `wandb` (wandb.init keywords), or None without --wandb."""
    if not args.wandb:
        return None
    return {"project": args.wandb_project or "esac-mjx",
            "mode": args.wandb_mode or os.environ.get("WANDB_MODE") or "offline"}
