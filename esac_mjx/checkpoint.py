"""Whole-train-state checkpoints with orbax (params, targets, optimizers, alpha, RNG, rings, envs,
replay) and run metadata so a checkpoint from another config is refused by name."""
from __future__ import annotations

import dataclasses
import json
import os
from typing import Any, Callable

import jax
import numpy as np

from esac_mjx.config import EXECUTION_ONLY, ESACConfig
from esac_mjx.diagnostics import nonfinite_report  # noqa: F401  (moved to diagnostics)


def run_meta(cfg: ESACConfig, environment: Any, num_envs: int, episode_length: int, num_seeds: int,
             seed: int, num_timesteps: int, obs_dim: int, action_dim: int) -> dict[str, Any]:
    env_name = environment if isinstance(environment, str) else type(environment).__name__
    return {"config": json.loads(json.dumps(dataclasses.asdict(cfg))), "env": env_name,
            "num_envs": num_envs, "episode_length": episode_length, "num_seeds": num_seeds,
            "seed": seed, "num_timesteps": num_timesteps, "obs_dim": obs_dim, "action_dim": action_dim}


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


def _pack(state: Any, with_replay: bool = True) -> dict[str, Any]:
    """Leaves by flat index, zero-size ones dropped (orbax refuses them; MJX Data has some).
    Without the replay buffer its leaves are dropped too and restore as an empty buffer."""
    skip = set()
    if not with_replay:
        skip = {id(x) for x in jax.tree_util.tree_leaves(state.seeds.replay)}
    leaves = jax.tree_util.tree_leaves(state)
    return {f"{i:05d}": x for i, x in enumerate(leaves) if x.size > 0 and id(x) not in skip}


def _unpack(like: Any, packed: dict[str, Any]) -> Any:
    leaves, treedef = jax.tree_util.tree_flatten(like)
    return jax.tree_util.tree_unflatten(
        treedef, [packed.get(f"{i:05d}", x) for i, x in enumerate(leaves)])


def save(m: _Manager, step: int, state: Any, meta: dict[str, Any], policy: Any) -> None:
    """Atomic (orbax writes to a temporary directory and renames it); waits for completion so a
    kill after this returns never leaves the newest checkpoint half written."""
    import orbax.checkpoint as ocp
    m.mgr.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(_pack(state, m.with_replay)),
        policy=ocp.args.StandardSave(policy),
        meta=ocp.args.JsonSave({**meta, "with_replay": m.with_replay})))
    m.mgr.wait_until_finished()


def _mismatch(saved: dict[str, Any], meta: dict[str, Any]) -> list[str]:
    out = []
    for k, v in meta.items():
        if k == "config":
            for f, fv in v.items():
                if f not in EXECUTION_ONLY and saved["config"].get(f) != fv:
                    out.append(f"config.{f}: checkpoint {saved['config'].get(f)!r} vs now {fv!r}")
        elif saved.get(k) != v:
            out.append(f"{k}: checkpoint {saved.get(k)!r} vs now {v!r}")
    return out


def restore(path: str, like: Any, meta: dict[str, Any]) -> tuple[Any, int]:
    """Latest readable checkpoint under `path` -> (state, epochs done). Refuses other configs."""
    import orbax.checkpoint as ocp
    mgr = manager(path).mgr
    steps = sorted(mgr.all_steps(), reverse=True)
    if not steps:
        raise FileNotFoundError(f"no checkpoint found under {path!r}")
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
        packed = _pack(like, saved_meta.get("with_replay", True))
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, packed)
        try:
            out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))
        except Exception as e:
            errors.append(f"step {step}: {e}")
            continue
        if errors:
            print(f"[esac-mjx] skipped unreadable checkpoints: {errors}")
        mgr.close()
        return _unpack(like, out["state"]), step
    raise RuntimeError(f"no readable checkpoint under {path!r}: {errors}")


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
        raise ValueError(f"--seed-index {seed_index} out of range: the run has {cli['num_seeds']} seed(s)")
    return cli, steps


def saved_steps(run_dir: str) -> list[int]:
    """The finished checkpoint steps of an esac-train run directory, oldest first (orbax writes each
    step to a directory named by its number, and a step still being written under another name)."""
    ckpt = os.path.join(run_dir, "checkpoints")
    return sorted(int(d) for d in os.listdir(ckpt) if d.isdigit()) if os.path.isdir(ckpt) else []


def load_params(path: str, step: int | None = None, seed_index: int = 0
                ) -> tuple[ESACConfig, dict[str, Any], dict[str, Any]]:
    """(config, run meta, {"policy", "critic"} params of seed `seed_index`) of a checkpoint
    directory, newest step unless `step`: no training state needed."""
    import orbax.checkpoint as ocp

    mgr = manager(path).mgr
    step = step if step is not None else mgr.latest_step()
    if step is None:
        raise FileNotFoundError(f"no checkpoint found under {path!r}")
    meta = mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    fields = {f.name for f in dataclasses.fields(ESACConfig)}
    cfg = ESACConfig(**{k: tuple(v) if isinstance(v, list) else v
                        for k, v in meta["config"].items() if k in fields})
    params = mgr.restore(step, args=ocp.args.Composite(policy=ocp.args.StandardRestore()))["policy"]
    mgr.close()
    return cfg, meta, jax.tree_util.tree_map(lambda x: np.asarray(x)[seed_index], params)


def load_policy(path: str, step: int | None = None, seed_index: int = 0
                ) -> Callable[[jax.Array, jax.Array], jax.Array]:
    """Inference function `policy(obs, key) -> action` of a saved run (deterministic rule), built
    from the checkpoint's config and its policy/critic params alone: no training state needed."""
    from esac_mjx.agent import Agent

    cfg, meta, params = load_params(path, step, seed_index)
    agent = Agent(cfg, meta["obs_dim"], meta["action_dim"], total_updates=1)

    @jax.jit
    def policy(obs, key):
        o = obs[None] if obs.ndim == 1 else obs
        a = agent.deterministic_action(params["policy"], params["critic"], o, key)
        return a[0] if obs.ndim == 1 else a

    return policy
