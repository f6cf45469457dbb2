"""Whole-train-state checkpoints with orbax (params, targets, optimizers, alpha, RNG, rings, envs,
replay) and run metadata so a checkpoint from another config is refused by name."""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax
import numpy as np

from esac_mjx.config import ESACConfig


def run_meta(cfg: ESACConfig, environment: Any, num_envs: int, episode_length: int, num_seeds: int,
             seed: int, num_timesteps: int) -> dict[str, Any]:
    env_name = environment if isinstance(environment, str) else type(environment).__name__
    return {"config": json.loads(json.dumps(dataclasses.asdict(cfg))), "env": env_name,
            "num_envs": num_envs, "episode_length": episode_length, "num_seeds": num_seeds,
            "seed": seed, "num_timesteps": num_timesteps}


def manager(directory: str, max_to_keep: int = 3):
    import orbax.checkpoint as ocp
    return ocp.CheckpointManager(os.path.abspath(directory),
                                 options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep))


def _pack(state: Any) -> dict[str, Any]:
    """Leaves by flat index, zero-size ones dropped (orbax refuses them; MJX Data has some)."""
    leaves = jax.tree_util.tree_leaves(state)
    return {f"{i:05d}": x for i, x in enumerate(leaves) if x.size > 0}


def _unpack(like: Any, packed: dict[str, Any]) -> Any:
    leaves, treedef = jax.tree_util.tree_flatten(like)
    return jax.tree_util.tree_unflatten(
        treedef, [packed.get(f"{i:05d}", x) for i, x in enumerate(leaves)])


def save(mgr, step: int, state: Any, meta: dict[str, Any]) -> None:
    import orbax.checkpoint as ocp
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(_pack(state)),
                                           meta=ocp.args.JsonSave(meta)))


def _mismatch(saved: dict[str, Any], meta: dict[str, Any]) -> list[str]:
    out = []
    for k, v in meta.items():
        if k == "config":
            for f, fv in v.items():
                if saved["config"].get(f) != fv:
                    out.append(f"config.{f}: checkpoint {saved['config'].get(f)!r} vs now {fv!r}")
        elif k not in ("num_timesteps",) and saved.get(k) != v:
            out.append(f"{k}: checkpoint {saved.get(k)!r} vs now {v!r}")
    return out


def restore(path: str, like: Any, meta: dict[str, Any]) -> tuple[Any, int]:
    """Latest readable checkpoint under `path` -> (state, epochs done). Refuses other configs."""
    import orbax.checkpoint as ocp
    mgr = manager(path)
    steps = sorted(mgr.all_steps(), reverse=True)
    if not steps:
        raise FileNotFoundError(f"no checkpoint found under {path!r}")
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, _pack(like))
    errors = []
    for step in steps:
        try:
            saved_meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # corrupt or partial: report and fall back to the previous one
            errors.append(f"step {step}: {e}")
            continue
        bad = _mismatch(saved_meta, meta)
        if bad:
            raise ValueError(f"checkpoint {path!r} is from a different run; mismatched: " + "; ".join(bad))
        try:
            out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
        except Exception as e:
            errors.append(f"step {step}: {e}")
            continue
        if errors:
            print(f"[esac-mjx] skipped unreadable checkpoints: {errors}")
        return _unpack(like, out["state"]), step
    raise RuntimeError(f"no readable checkpoint under {path!r}: {errors}")


def nonfinite_report(metrics: dict[str, Any]) -> list[str]:
    """Names of logged float quantities (losses, Q values, alpha, returns) holding NaN/inf."""
    bad = []
    for k, v in metrics.items():
        a = np.asarray(v)
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            bad.append(k)
    return bad
