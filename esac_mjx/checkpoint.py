"""Whole-train-state checkpoints with orbax (params, targets, optimizers, alpha, RNG, rings, envs,
replay) and run metadata so a checkpoint from another config is refused by name."""
from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from esac_mjx.config import EXECUTION_ONLY, ESACConfig
from esac_mjx.diagnostics import nonfinite_report  # noqa: F401  (moved to diagnostics)


def run_meta(cfg: ESACConfig, environment: Any, num_envs: int, episode_length: int, num_seeds: int,
             seed: int, num_timesteps: int, obs_dim: int, action_dim: int) -> dict[str, Any]:
    env_name = environment if isinstance(environment, str) else type(environment).__name__
    return {"config": json.loads(json.dumps(dataclasses.asdict(cfg))), "env": env_name,
            "num_envs": num_envs, "episode_length": episode_length, "num_seeds": num_seeds,
            "seed": seed, "num_timesteps": num_timesteps, "obs_dim": obs_dim,
            "action_dim": action_dim}


class _Manager:
    """orbax CheckpointManager plus whether this run's checkpoints hold the replay buffer."""

    def __init__(self, mgr, with_replay: bool):
        self.mgr, self.with_replay = mgr, with_replay

    def close(self) -> None:
        self.mgr.wait_until_finished()
        self.mgr.close()


def manager(directory: str, max_to_keep: int = 3, with_replay: bool = True) -> _Manager:
    import orbax.checkpoint as ocp
    if max_to_keep < 1:
        raise ValueError(f"checkpoint_keep={max_to_keep} must be >= 1")
    return _Manager(ocp.CheckpointManager(os.path.abspath(directory),
                                          options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep)),
                    with_replay)


# State leaves are keyed by their tree path (jax.tree_util.keystr: ".seeds.agent.log_alpha"), so
# adding a leaf renumbers nothing. Format 1 (keys "00000", ... by flat index) still loads where the
# state's leaves match it one to one.
STATE_FORMAT = 2
# Leaf paths (keystr prefixes) that keep their freshly initialised value when a checkpoint predates
# them, instead of refusing the restore. Only for leaves whose value changes nothing that training
# computes; none does today, so a checkpoint lacking any leaf is refused by name.
MAY_START_FRESH: tuple[str, ...] = ()
_REPLAY = ".seeds.replay"


def _named_leaves(state: Any, with_replay: bool = True) -> dict[str, Any]:
    """{path: leaf} of the leaves a checkpoint holds: zero-size ones dropped (orbax refuses them;
    MJX Data has some), and the replay buffer's too without it (it restores empty)."""
    out = {}
    for path, x in jax.tree_util.tree_flatten_with_path(state)[0]:
        name = jax.tree_util.keystr(path)
        if x.size == 0 or (not with_replay and _under(name, _REPLAY)):
            continue
        out[name] = x
    return out


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith((prefix + ".", prefix + "["))


def _legacy_leaves(state: Any, with_replay: bool = True) -> dict[str, Any]:
    """Format 1: the same leaves keyed by their flat index among all leaves."""
    kept = _named_leaves(state, with_replay)
    paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(state)[0]]
    return {f"{i:05d}": kept[n] for i, n in enumerate(paths) if n in kept}


def _pack(state: Any, with_replay: bool = True) -> dict[str, Any]:
    return _named_leaves(state, with_replay)


def _unpack(like: Any, packed: dict[str, Any], legacy: bool = False) -> Any:
    flat, treedef = jax.tree_util.tree_flatten_with_path(like)
    names = [f"{i:05d}" if legacy else jax.tree_util.keystr(p) for i, (p, _) in enumerate(flat)]
    leaves = [packed.get(n, x) for n, (_, x) in zip(names, flat)]
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.ndarray, np.generic, jax.Array)):
        return np.asarray(v).tolist()
    return v if v is None or isinstance(v, (str, int, float, bool)) else str(v)


def save(m: _Manager, step: int, state: Any, meta: dict[str, Any], policy: Any,
         metrics: dict[str, Any] | None = None) -> None:
    """Atomic (orbax writes to a temporary directory and renames it); waits for completion so a
    kill after this returns never leaves the newest checkpoint half written. `metrics`, the host
    metrics of the epoch just done, go into the JSON meta: a kill between this save and the
    metrics.jsonl write then loses no row (the CLI rebuilds it on --resume)."""
    import orbax.checkpoint as ocp
    extra = {"with_replay": m.with_replay, "state_format": STATE_FORMAT}
    if metrics is not None:
        extra["metrics"] = _jsonable(metrics)
    m.mgr.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(_pack(state, m.with_replay)),
        policy=ocp.args.StandardSave(policy),
        meta=ocp.args.JsonSave({**meta, **extra})))
    m.mgr.wait_until_finished()


def _mismatch(saved: dict[str, Any], meta: dict[str, Any]) -> list[str]:
    """The meta entries that differ. A config field the checkpoint lacks (added to ESACConfig
    after it was written) counts as its default: the run it came from behaved that way."""
    out = []
    for k, v in meta.items():
        if k == "config":
            was = {**json.loads(json.dumps(dataclasses.asdict(ESACConfig()))), **saved["config"]}
            for f, fv in v.items():
                if f not in EXECUTION_ONLY and was.get(f) != fv:
                    out.append(f"config.{f}: checkpoint {was.get(f)!r} vs now {fv!r}")
        elif saved.get(k) != v:
            out.append(f"{k}: checkpoint {saved.get(k)!r} vs now {v!r}")
    return out


def _listing(names: list[str], most: int = 6) -> str:
    return ", ".join(names[:most]) + (f" and {len(names) - most} more" if len(names) > most else "")


def _expected(like: Any, saved: dict[str, Any], step: int, with_replay: bool
              ) -> tuple[dict[str, Any], bool]:
    """(the leaves of `like` to read, keyed as checkpoint `step` keys them; whether it is format 1).
    ValueError, one line naming the leaves, where the checkpoint and the state disagree."""
    legacy = bool(saved) and all(k.isdigit() for k in saved)
    want = (_legacy_leaves if legacy else _named_leaves)(like, with_replay)
    fresh = [n for n in want if n not in saved and any(_under(n, p) for p in MAY_START_FRESH)]
    missing = [n for n in want if n not in saved and n not in fresh]
    extra = [n for n in saved if n not in want]
    shape = [n for n in want if n in saved and (tuple(saved[n].shape), np.dtype(saved[n].dtype))
             != (tuple(want[n].shape), np.dtype(want[n].dtype))]
    if legacy and (missing or extra or shape):
        raise ValueError(f"checkpoint {step} keys its leaves by position (an older esac-mjx) and "
                         "the train state has changed since, so it cannot be resumed; esac-eval "
                         "still reads its policy")
    if missing:
        raise ValueError(f"checkpoint {step} lacks state leaves that the train state has now: "
                         f"{_listing(missing)}; it cannot be resumed exactly (start a new run; "
                         "esac-eval still reads its policy)")
    if extra or shape:
        what = (f"leaves the train state no longer has: {_listing(extra)}" if extra else
                f"leaves of another shape or dtype: {_listing(shape)}")
        raise ValueError(f"checkpoint {step} holds {what}; it cannot be resumed exactly")
    if fresh:
        print(f"[esac-mjx] checkpoint {step} predates {_listing(fresh)}: starting those fresh")
    return {n: x for n, x in want.items() if n in saved}, legacy


def _short(e: BaseException) -> str:
    text = (str(e).strip().splitlines() or [type(e).__name__])[0]
    return (text[:117] + "...") if len(text) > 120 else text


def _move_aside(path: str, step: int) -> str:
    """Rename checkpoint `step` to corrupt-<step>[-n] (kept for inspection, out of orbax's way, so
    the epoch it held is saved again under its own number)."""
    dest = os.path.join(path, f"corrupt-{step}")
    n = 1
    while os.path.exists(dest):
        n += 1
        dest = os.path.join(path, f"corrupt-{step}-{n}")
    if jax.process_index() == 0:  # one shared directory: one process renames
        os.rename(os.path.join(path, str(step)), dest)
    return dest


def _read_meta(mgr: Any, step: int) -> dict[str, Any]:
    import orbax.checkpoint as ocp
    meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    if not isinstance(meta, dict) or "config" not in meta:
        raise ValueError("its meta is not a run's")
    return meta


def restore(path: str, like: Any, meta: dict[str, Any]) -> tuple[Any, int]:
    """Latest readable checkpoint under `path` -> (state, epochs done). Refuses other configs
    (ValueError naming the fields) and checkpoints whose leaves differ from `like` (naming the
    leaves). An unreadable one is moved aside to corrupt-<step>/ with one line, and the one
    before it is tried: then the next save writes the re-run epoch under its own number."""
    import orbax.checkpoint as ocp
    from etils import epath

    from esac_mjx.rundir import quiet_failures
    mgr = manager(path).mgr
    steps = sorted(mgr.all_steps(), reverse=True)
    if not steps:
        raise FileNotFoundError(f"no checkpoint found under {path!r}")
    try:
        for step in steps:
            try:
                with quiet_failures():
                    saved_meta = _read_meta(mgr, step)
                    tree = ocp.StandardCheckpointHandler().metadata(
                        epath.Path(os.path.abspath(os.path.join(path, str(step), "state"))))
                    saved = dict(getattr(tree, "tree", tree))
            except Exception as e:  # noqa: BLE001 - corrupt or partial
                _report(path, step, e, steps)
                continue
            bad = _mismatch(saved_meta, meta)
            if bad:
                raise ValueError(f"checkpoint {path!r} is from a different run; mismatched: "
                                 + "; ".join(bad))
            want, legacy = _expected(like, saved, step, saved_meta.get("with_replay", True))
            abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, want)
            try:
                with quiet_failures():
                    out = mgr.restore(step, args=ocp.args.Composite(
                        state=ocp.args.StandardRestore(abstract)))
            except Exception as e:  # noqa: BLE001
                _report(path, step, e, steps)
                continue
            return _unpack(like, out["state"], legacy), step
    finally:
        mgr.close()
    raise RuntimeError(f"no readable checkpoint under {path!r} (each one was moved aside to "
                       "corrupt-<step>/)")


def _report(path: str, step: int, e: BaseException, steps: list[int]) -> None:
    dest = _move_aside(path, step)
    older = [s for s in steps if s < step]
    then = f"trying checkpoint {older[0]}" if older else "no older checkpoint is left"
    print(f"[esac-mjx] checkpoint {step} is unreadable ({_short(e)}); moved it aside to "
          f"{dest}; {then}", flush=True)


def saved_metrics(path: str, step: int) -> dict[str, Any] | None:
    """The epoch metrics checkpoint `step` under `path` was saved with (None: none, or
    unreadable). Plain JSON: no orbax needed."""
    try:
        with open(os.path.join(path, str(step), "meta", "metadata")) as fh:
            m = json.load(fh).get("metrics")
        return m if isinstance(m, dict) else None
    except (OSError, ValueError, AttributeError):
        return None


def check_run_dir(run_dir: str, seed_index: int = 0,
                  step: int | None = None) -> tuple[dict[str, Any], list[int]]:
    """(the run's CLI args from config.json, its checkpoint steps) of an esac-train run directory;
    ValueError naming what is wrong (no config, no checkpoint, unknown step, seed out of range)."""
    try:
        with open(os.path.join(run_dir, "config.json")) as fh:
            cli = json.load(fh)["cli"]
    except (OSError, KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"{run_dir!r} has no readable config.json ({e})") from None
    steps = saved_steps(run_dir)
    if not steps:
        raise ValueError(f"no checkpoint under {os.path.join(run_dir, 'checkpoints')!r} "
                         "(was it run with --no-checkpoint?)")
    if step is not None and step not in steps:
        raise ValueError(f"no checkpoint step {step}; kept: {steps}")
    if not 0 <= seed_index < cli["num_seeds"]:
        raise ValueError(f"--seed-index {seed_index} out of range: the run has "
                         f"{cli['num_seeds']} seed(s)")
    return cli, steps


def saved_steps(run_dir: str) -> list[int]:
    """The finished checkpoint steps of an esac-train run directory, oldest first (orbax writes each
    step to a directory named by its number, and a step still being written under another name)."""
    ckpt = os.path.join(run_dir, "checkpoints")
    return sorted(int(d) for d in os.listdir(ckpt) if d.isdigit()) if os.path.isdir(ckpt) else []


def _local_target(path: str, step: int) -> Any:
    """The saved params' shapes and dtypes on this process's first device: a checkpoint written
    sharded over other devices (several hosts) then loads here too; without a target orbax asks for
    the devices it was saved from."""
    import orbax.checkpoint as ocp
    saved = ocp.StandardCheckpointer().metadata(os.path.join(os.path.abspath(path), str(step),
                                                             "policy"))
    device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return jax.tree_util.tree_map(
        lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype, sharding=device),
        getattr(saved, "item_metadata", saved))


def load_params(path: str, step: int | None = None, seed_index: int | None = 0,
                report: Callable[[str], None] | None = print
                ) -> tuple[ESACConfig, dict[str, Any], dict[str, Any]]:
    """(config, run meta, {"policy", "critic"} params of seed `seed_index`, or of every seed along
    a leading axis if None) of a checkpoint directory, newest readable step unless `step`: no
    training state needed. Without `step`, an unreadable checkpoint is skipped with one line to
    `report`; meta["step"] is the one read."""
    import orbax.checkpoint as ocp

    from esac_mjx.rundir import quiet_failures
    mgr = manager(path).mgr
    steps = [step] if step is not None else sorted(mgr.all_steps(), reverse=True)
    if not steps:
        raise FileNotFoundError(f"no checkpoint found under {path!r}")
    try:
        for s in steps:
            try:
                with quiet_failures():
                    meta = _read_meta(mgr, s)
                    fields = {f.name for f in dataclasses.fields(ESACConfig)}
                    cfg = ESACConfig(**{k: v for k, v in meta["config"].items() if k in fields})
                    params = mgr.restore(s, args=ocp.args.Composite(
                        policy=ocp.args.StandardRestore(_local_target(path, s))))["policy"]
                    pick = (slice(None),) if seed_index is None else seed_index
                    params = jax.tree_util.tree_map(lambda x: np.asarray(x)[pick], params)
            except Exception as e:  # noqa: BLE001 - corrupt or partial
                if step is not None:
                    raise RuntimeError(f"checkpoint {s} under {path!r} is unreadable "
                                       f"({_short(e)})") from None
                if report is not None:
                    report(f"skipping unreadable checkpoint {s} ({_short(e)})")
                continue
            return cfg, {**meta, "step": s}, params
    finally:
        mgr.close()
    raise RuntimeError(f"no readable checkpoint under {path!r}")


def load_policy(path: str, step: int | None = None, seed_index: int = 0,
                report: Callable[[str], None] | None = print
                ) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """Inference function `policy(obs, key) -> action` of a saved run (deterministic rule), built
    from the checkpoint's config and its policy/critic params alone (and the observation
    statistics of a normalize_observations run): no training state needed.
    `policy.step` is the checkpoint it came from (see load_params for unreadable ones)."""
    from esac_mjx.agent import Agent
    from esac_mjx.policy import observe, stats_of

    cfg, meta, params = load_params(path, step, seed_index, report)
    agent = Agent(cfg, meta["obs_dim"], meta["action_dim"], total_updates=1)
    stats = stats_of(params)

    @jax.jit
    def policy(obs, key):
        o = observe(stats, obs[None] if obs.ndim == 1 else obs)
        a = agent.deterministic_action(params["policy"], params["critic"], o, key)
        return a[0] if obs.ndim == 1 else a

    policy.step = meta["step"]
    return policy
