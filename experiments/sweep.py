r"""Resumable sweeps: every (preset, env, overrides) group is one `train()` call with all seeds
vmapped, logged to JSONL one row per seed per epoch plus a final row per seed.

    python -m experiments.sweep --presets esac_flow,sac --envs ant,hopper --num-seeds 5 \
        --num-timesteps 1000000 --override hidden=512,512 --out results.jsonl

Each `--override` is one overrides set (a group per set); several fields go in one set separated
by spaces, ';' or commas ("hidden=512,512,critic_hidden=512,512"), and an empty `--override ""`
is the preset unchanged. Values are parsed by the config field's type (tuples: comma- or
'x'-separated ints). Rerunning the same command skips groups whose final rows are all present.

Row fields: preset, env, overrides, label, seed, epoch, env_steps, eval_return_mean (this seed's
mean over eval episodes), eval_return_std, eval_episode_length (their mean length), wall_time_s,
num_timesteps, num_envs, episode_length, num_evals, num_eval_envs, device, date, run_id, final,
and on epoch rows the epoch's training readings (TRAIN_FIELDS, each as train_<name>: the
temperature, Q level and the TD target's pessimism, losses, importance-weight entropy, training
episodes' return and length: what tells a policy that stalls from one that diverges, or one that
falls early from one that stands still) and the run's diag_* diagnostics (esac_mjx.diagnostics)
once the replay holds the probe batch.
A group that raised writes one row with "error" (and seed None) and the sweep goes on. With
--checkpoint-dir a group cut short continues from its last finished epoch when the command runs
again (the final row's wall_time_s then counts only the last call).
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import json
import os
import re
import sys
import time
import traceback
import uuid
from collections.abc import Iterable, Sequence
from typing import Any

from esac_mjx.provenance import code_commit, device_name
from experiments.cli_args import add_flags, csv

KEY_FIELDS = ("preset", "env", "overrides", "num_timesteps", "num_envs", "episode_length")
# Per-seed training metrics copied into each epoch row (train_<name>; absent ones are skipped).
TRAIN_FIELDS = ("alpha", "q_mean", "target_pessimism", "critic_loss", "policy_loss",
                "weight_entropy", "candidate_std", "candidate_saturation",
                "train_episode_return", "train_episode_length")


def train_key(name: str) -> str:
    """The row key of training metric `name` (TRAIN_FIELDS): train_<name>, once."""
    return name if name.startswith("train_") else f"train_{name}"


# ----------------------------------------------------------------------------- overrides
def jsonable(value: Any) -> Any:
    """Overrides as JSON values: tuples -> lists, numpy scalars -> Python, keys sorted."""
    if isinstance(value, dict):
        return {str(k): jsonable(value[k]) for k in sorted(value)}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if hasattr(value, "item") and not isinstance(value, (str, bytes)):
        return value.item()
    return value


def config_overrides(overrides: dict[str, Any]) -> dict[str, Any]:
    """JSON-read overrides back to config values (lists -> tuples)."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}


def _fmt_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return ",".join(str(x) for x in v)
    return str(v)


def label_of(preset: str, overrides: dict[str, Any] | None) -> str:
    """'sdac' or 'sdac (hidden=512,512,512)': the method name the report uses."""
    ov = jsonable(overrides or {})
    if not ov:
        return preset
    return f"{preset} ({' '.join(f'{k}={_fmt_value(v)}' for k, v in ov.items())})"


def _parse_bool(text: str) -> bool:
    t = text.strip().lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"{text!r} is not a boolean (use true/false)")


def _parse_field(name: str, text: str) -> Any:
    from esac_mjx.config import ESACConfig

    fields = {f.name: f for f in dataclasses.fields(ESACConfig)}
    if name not in fields:
        raise ValueError(f"unknown config field {name!r} in override; known fields: "
                         f"{sorted(fields)}")
    default = fields[name].default
    try:
        if isinstance(default, bool):
            return _parse_bool(text)
        if isinstance(default, tuple):
            return tuple(int(x) for x in re.split(r"[,x]", text) if x.strip())
        if isinstance(default, int):
            return int(text)
        if isinstance(default, float):
            return float(text)
    except ValueError as e:
        raise ValueError(f"override {name}={text!r}: cannot parse as "
                         f"{type(default).__name__} ({e})")
    return text


def parse_override(text: str) -> dict[str, Any]:
    """'hidden=512,512 critic_hidden=512,512' (or ';' / ',' between fields) -> dict. '' -> {}."""
    text = text.strip()
    if text in ("", "none", "{}"):
        return {}
    out: dict[str, Any] = {}
    for part in re.split(r"[\s;]+|,(?=\s*[A-Za-z_]\w*\s*=)", text):
        if not part:
            continue
        if "=" not in part:
            raise ValueError(f"override {part!r} in {text!r} is not key=value")
        k, v = part.split("=", 1)
        out[k.strip()] = _parse_field(k.strip(), v.strip())
    return out


# ----------------------------------------------------------------------------- the JSONL log
def read_rows(path: str) -> list[dict]:
    """Every row of a sweep log (a truncated last line, e.g. from a killed run, is skipped)."""
    rows: list[dict] = []
    if not os.path.exists(path):
        return rows
    with open(path) as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                print(f"[sweep] warning: {path}:{n} is not JSON (truncated?); skipped",
                      file=sys.stderr)
    return rows


def group_key(row: dict) -> tuple:
    return tuple(json.dumps(jsonable(row[k]), sort_keys=True) for k in KEY_FIELDS)


def finished_seeds(rows: Iterable[dict]) -> dict[tuple, set[int]]:
    """group key -> seeds that have a final row."""
    done: dict[tuple, set[int]] = {}
    for r in rows:
        if r.get("final") and "error" not in r:
            done.setdefault(group_key(r), set()).add(int(r["seed"]))
    return done


class _Writer:
    def __init__(self, path: str):
        self.path = path
        d = os.path.dirname(os.path.abspath(path))
        os.makedirs(d, exist_ok=True)
        # A killed run may have left a partial line: start ours on a fresh one.
        if os.path.exists(path) and os.path.getsize(path) > 0:
            with open(path, "rb") as f:
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":
                    with open(path, "a") as g:
                        g.write("\n")

    def write(self, rows: list[dict]) -> None:
        with open(self.path, "a") as f:
            for r in rows:
                f.write(json.dumps(r) + "\n")
            f.flush()


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


# ----------------------------------------------------------------------------- the sweep
def group_dir(checkpoint_dir: str, base: dict, seeds: Sequence[int] = ()) -> str:
    """A group's checkpoint directory: readable label and env, plus a hash of its whole key, its
    evaluation settings and its seeds (runs differing only in num_timesteps or seeds must not
    share one)."""
    key = json.dumps([group_key(base), base.get("num_evals"), base.get("num_eval_envs"),
                      list(seeds)]).encode()
    slug = re.sub(r"[^\w.=,-]+", "_", f"{base['label']}_{base['env']}").strip("_")[:80]
    return os.path.join(checkpoint_dir, f"{slug}_{hashlib.sha1(key).hexdigest()[:10]}")


def resume_point(gdir: str, base: dict | None = None) -> tuple[str | None, str]:
    """(checkpoint path to restore or None, run_id): a resumed group keeps its first run_id, so the
    report's curve joins the epochs logged before and after the interruption. A new group's
    `base` row fields go to gdir/group.json, so scripts can find a group by its overrides
    (the directory name is cut at 80 characters)."""
    from esac_mjx.checkpoint import saved_steps

    id_file = os.path.join(gdir, "run_id")
    if saved_steps(gdir) and os.path.exists(id_file):
        with open(id_file) as f:
            return os.path.join(gdir, "checkpoints"), f.read().strip()
    os.makedirs(gdir, exist_ok=True)
    if base is not None:
        with open(os.path.join(gdir, "group.json"), "w") as f:
            json.dump(jsonable(base), f, sort_keys=True)
    run_id = uuid.uuid4().hex[:12]
    with open(id_file, "w") as f:
        f.write(run_id)
    return None, run_id


def run_sweep(grid: dict[str, Any], out_jsonl: str, *, num_timesteps: int, num_envs: int = 5,
              episode_length: int = 1000, num_evals: int = 10, num_eval_envs: int = 10,
              seed: int = 0, checkpoint_dir: str | None = None) -> list[dict]:
    """Train every (preset, env, overrides) group of `grid` = {"presets": [...], "envs": [...],
    "num_seeds": n, "overrides": [dict, ...] (default [{}])}, seeds seed..seed+n-1 vmapped in one
    program per group, appending rows to `out_jsonl` as epochs finish. Groups whose final rows
    for all n seeds are already in `out_jsonl` (same preset, env, overrides, num_timesteps,
    num_envs, episode_length) are skipped. Every config is validated before anything trains.
    With `checkpoint_dir`, each group saves its train state after every epoch in its own
    subdirectory (`group_dir`), and a group cut short (killed, time limit) continues from its last
    finished epoch when the same sweep runs again. Rows carry the run's `diag_*` diagnostics.
    Returns the rows appended by this call (error rows included)."""
    from esac_mjx import envs, presets
    from esac_mjx.loop import train
    from esac_mjx.validation import check_train_args

    num_seeds = int(grid.get("num_seeds", 1))
    override_sets = [dict(o) for o in (grid.get("overrides") or [{}])]
    for env in grid["envs"]:
        envs.check_name(env)
    groups = []
    for env in grid["envs"]:                 # env-major: an interrupted sweep has whole columns
        for preset in grid["presets"]:
            for ov in override_sets:
                try:  # a bad preset / field / value fails here, before anything trains
                    cfg = presets.get(preset, **ov)
                except TypeError as e:  # an unknown field name
                    raise ValueError(f"overrides {ov!r} for preset {preset!r}: {e}") from None
                check_train_args(environment=env, num_timesteps=num_timesteps, num_envs=num_envs,
                                 episode_length=episode_length, num_seeds=num_seeds,
                                 num_evals=num_evals, num_eval_envs=num_eval_envs, config=cfg)
                groups.append((preset, env, ov, cfg))

    writer = _Writer(out_jsonl)
    done = finished_seeds(read_rows(out_jsonl))
    device = device_name()
    seeds = list(range(seed, seed + num_seeds))
    appended: list[dict] = []
    for i, (preset, env, ov, cfg) in enumerate(groups, 1):
        label = label_of(preset, ov)
        base = {"preset": preset, "env": env, "overrides": jsonable(ov), "label": label,
                "num_timesteps": num_timesteps, "num_envs": num_envs,
                "episode_length": episode_length, "num_evals": num_evals,
                "num_eval_envs": num_eval_envs, "device": device, "commit": code_commit()}
        if set(seeds) <= done.get(group_key(base), set()):
            print(f"[sweep] {i}/{len(groups)} {label} on {env}: complete in {out_jsonl}, skipped")
            continue
        gdir = group_dir(checkpoint_dir, base, seeds) if checkpoint_dir else None
        restore, run_id = resume_point(gdir, base) if gdir else (None, uuid.uuid4().hex[:12])
        print(f"[sweep] {i}/{len(groups)} {label} on {env}: {num_seeds} seeds x {num_timesteps} "
              "steps" + (f" (resuming {restore})" if restore else ""))

        def progress(step: int, m: dict, base=base, run_id=run_id, label=label, env=env) -> None:
            rows = []
            for j, s in enumerate(seeds):
                rows.append({**base, "seed": s, "epoch": int(m["epoch"]), "env_steps": int(step),
                             "eval_return_mean": float(m["eval_return_mean"][j]),
                             "eval_return_std": float(m["eval_return_std"][j]),
                             "eval_episode_length": float(m["eval_episode_length"][j]),
                             "wall_time_s": float(m["wall_time_s"]), "date": _now(),
                             "run_id": run_id, "final": False,
                             **{train_key(k): float(m[k][j]) for k in TRAIN_FIELDS if k in m},
                             **{k: float(v[j]) for k, v in m.items() if k.startswith("diag_")}})
            writer.write(rows)
            appended.extend(rows)
            r = [row["eval_return_mean"] for row in rows]
            mean = sum(r) / len(r)
            std = (sum((x - mean) ** 2 for x in r) / len(r)) ** 0.5
            print(f"[sweep]   {label} {env} step {step}: eval {mean:.2f} ± {std:.2f} "
                  f"({m['wall_time_s']:.0f} s)", flush=True)

        t0 = time.time()
        try:
            _, _, metrics = train(env, num_timesteps, config=cfg, num_envs=num_envs,
                                  episode_length=episode_length, num_seeds=num_seeds, seed=seed,
                                  num_evals=num_evals, num_eval_envs=num_eval_envs,
                                  progress_fn=progress,
                                  checkpoint_logdir=(os.path.join(gdir, "checkpoints")
                                                     if gdir else None),
                                  restore_checkpoint_path=restore, native_metrics=True)
        except Exception as e:  # one diverged / failed group must not end a long sweep
            traceback.print_exc()
            row = {**base, "seed": None, "error": f"{type(e).__name__}: {e}", "date": _now(),
                   "wall_time_s": time.time() - t0, "run_id": run_id, "final": False}
            writer.write([row])
            appended.append(row)
            print(f"[sweep] {label} on {env} FAILED: {row['error']}", file=sys.stderr)
            continue
        wall = time.time() - t0
        rows = [{**base, "seed": s, "epoch": int(metrics["epoch"]),
                 "env_steps": int(metrics["env_steps"]),
                 "eval_return_mean": float(metrics["eval_return_mean"][j]),
                 "eval_return_std": float(metrics["eval_return_std"][j]),
                 "eval_episode_length": float(metrics["eval_episode_length"][j]),
                 "wall_time_s": wall, "date": _now(), "run_id": run_id, "final": True}
                for j, s in enumerate(seeds)]
        writer.write(rows)
        appended.extend(rows)
    return appended


# ----------------------------------------------------------------------------- CLI
_csv = csv  # the name the table scripts import


def add_run_args(p: argparse.ArgumentParser, *, num_timesteps: int | None = 1_000_000,
                 num_seeds: int = 5) -> None:
    """Flags shared by the sweep and table CLIs (paper protocol defaults)."""
    add_flags(p, num_seeds=num_seeds, num_timesteps=num_timesteps, num_envs=5, episode_length=1000,
              num_evals=10, num_eval_envs=10, seed=0, checkpoint_dir=None)


def add_common_override_arg(p: argparse.ArgumentParser) -> None:
    """`--override KEY=VALUE` for the table CLIs: fields set in every group they run."""
    add_flags(p, override=[])


def common_overrides(p: argparse.ArgumentParser, args: argparse.Namespace) -> dict[str, Any]:
    """The parsed `--override`s of `add_common_override_arg` (a bad one exits via p.error)."""
    try:
        return parse_override(" ".join(args.override))
    except ValueError as e:
        p.error(str(e))


def run_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    return {"num_timesteps": args.num_timesteps, "num_envs": args.num_envs,
            "episode_length": args.episode_length, "num_evals": args.num_evals,
            "num_eval_envs": args.num_eval_envs, "seed": args.seed,
            "checkpoint_dir": args.checkpoint_dir}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.sweep", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_flags(p, presets=None, envs=None)
    p.add_argument("--override", action="append", default=None, metavar="KEY=VALUE[ KEY=VALUE]",
                   help="one overrides set per flag (repeatable); '' = the preset unchanged")
    p.add_argument("--out", default="results.jsonl", help="JSONL log (appended; resumable)")
    add_run_args(p)
    args = p.parse_args(argv)
    try:
        overrides = [parse_override(o) for o in (args.override or [""])]
    except ValueError as e:
        p.error(str(e))
    grid = {"presets": args.presets, "envs": args.envs, "num_seeds": args.num_seeds,
            "overrides": overrides}
    try:
        rows = run_sweep(grid, args.out, **run_kwargs(args))
    except ValueError as e:  # raised before anything trains (bad env, preset, field or size)
        p.error(str(e))
    errors = [r for r in rows if "error" in r]
    for r in errors:
        print(f"[sweep] failed: {r['label']} on {r['env']}: {r['error']}", file=sys.stderr)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
