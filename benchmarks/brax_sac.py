"""Baseline: Brax's own SAC on an MJX-backed Brax env, timed for comparison with esac-mjx.

Run: python -m benchmarks.brax_sac --env inverted_pendulum --num-timesteps 4000 \
     --min-replay-size 500 --num-envs 5 --batch-size 64 --num-evals 2
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from experiments.cli_args import add_flags


def _device_put_replicated(x: Any, devices: Sequence[jax.Device]) -> Any:
    # Same contract as the removed jax API: a new leading axis of len(devices), slice i on
    # devices[i]. jit caches key on sharding *including mesh axis names*: naming the axis
    # "i" (brax SAC's pmap axis) makes the initial params look like post-training ones, and
    # jnp (not np) keeps weak_type as the original did; either mismatch made brax's eval
    # unroll recompile once more mid-run (measured: 3 compiles instead of 2).
    sharding = NamedSharding(Mesh(np.array(devices), ("i",)), PartitionSpec("i"))

    def put(v: Any) -> jax.Array:
        v = jnp.asarray(v)
        return jax.device_put(jnp.broadcast_to(v[None], (len(devices), *v.shape)), sharding)

    return jax.tree.map(put, x)


# brax 0.14.2 calls jax.device_put_replicated (sac/train.py, training/pmap.py), which jax
# 0.10 removed from the public namespace. Everything else brax SAC uses (jax.pmap, now
# shard_map-backed; addressable_shards in _unpmap; lax.pmean) still works, so this is the only shim.
if not hasattr(jax, "device_put_replicated"):
    jax.device_put_replicated = _device_put_replicated

# Imported after the shim so brax sees a complete jax. mujoco.mjx print()s "Failed to import
# warp" to stdout on import; send that to stderr so stdout stays pure JSON for callers.
with contextlib.redirect_stdout(sys.stderr):
    from brax import envs  # noqa: E402
    from brax.training.agents.sac import train as sac  # noqa: E402


def run_brax_sac(
    env_name: str,
    num_timesteps: int,
    num_envs: int,
    batch_size: int,
    grad_updates_per_step: int,
    episode_length: int = 1000,
    seed: int = 0,
    min_replay_size: int = 8192,
    max_replay_size: int | None = None,
    num_evals: int = 2,
    num_eval_envs: int = 128,
    **train_kwargs: Any,
) -> dict[str, Any]:
    """Train brax SAC on `brax.envs.get_environment(env_name, backend="mjx")` and time it.

    progress_fn fires at step 0 (after the first eval, if num_evals > 1) and after every
    epoch; epoch 1 also compiles prefill + training_epoch, and brax's Evaluator recompiles
    its unroll once on the first post-training eval (its fed-back state has new avals). So
    the steady-state window starts at the first post-epoch call when there are >= 2 of them
    (num_evals >= 3); otherwise it falls back to first..last call and `steady_state` is False.
    `train_env_steps_per_s` also takes brax's eval clock out of the window.
    Extra keyword arguments go straight to brax's `sac.train` (learning_rate, discounting, ...).
    """
    env = envs.get_environment(env_name, backend="mjx")
    calls: list[tuple[float, int, dict[str, Any]]] = []

    def progress_fn(step: int, metrics: dict[str, Any]) -> None:
        calls.append((time.perf_counter(), int(step), {k: float(v) for k, v in metrics.items()}))

    t0 = time.perf_counter()
    sac.train(
        environment=env, num_timesteps=num_timesteps, episode_length=episode_length,
        num_envs=num_envs, num_eval_envs=num_eval_envs, batch_size=batch_size,
        grad_updates_per_step=grad_updates_per_step, seed=seed, num_evals=num_evals,
        min_replay_size=min_replay_size, max_replay_size=max_replay_size,
        progress_fn=progress_fn, **train_kwargs,
    )
    wall_total = time.perf_counter() - t0

    post_epoch = [c for c in calls if c[1] > 0]
    steady = len(post_epoch) >= 2
    first, last = (post_epoch[0], post_epoch[-1]) if steady else (calls[0], calls[-1])
    window_s = last[0] - first[0]
    # Eval runs inside the window too; brax's cumulative eval clock lets us report it separately.
    window_eval_s = last[2].get("eval/walltime", 0.0) - first[2].get("eval/walltime", 0.0)
    final = last[2]
    return {
        "env_name": env_name,
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "num_devices": jax.local_device_count(),
        "env_steps": last[1],
        "wall_s_total": wall_total,
        "wall_s": window_s,
        "warmup_s": first[0] - t0,
        "steady_state": steady,
        "window_env_steps": last[1] - first[1],
        "env_steps_per_s": (last[1] - first[1]) / window_s if window_s > 0 else float("nan"),
        "window_eval_s": window_eval_s,
        "train_env_steps_per_s": (last[1] - first[1]) / (window_s - window_eval_s)
        if window_s > window_eval_s else float("nan"),
        # brax's own clock for the last epoch alone: no eval, but includes compile if it was
        # epoch 1.
        "brax_last_epoch_sps": final.get("training/sps", float("nan")),
        "final_eval_return": final.get("eval/episode_reward", float("nan")),
        "final_eval_return_std": final.get("eval/episode_reward_std", float("nan")),
        "num_progress_calls": len(calls),
        "config": {
            "num_timesteps": num_timesteps, "num_envs": num_envs, "batch_size": batch_size,
            "grad_updates_per_step": grad_updates_per_step, "episode_length": episode_length,
            "seed": seed, "min_replay_size": min_replay_size, "max_replay_size": max_replay_size,
            "num_evals": num_evals, "num_eval_envs": num_eval_envs, **train_kwargs,
        },
    }


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    add_flags(p, env="inverted_pendulum", num_timesteps=100_000, num_envs=128, batch_size=256,
              episode_length=1000, seed=0, num_evals=2, num_eval_envs=128)
    p.add_argument("--grad-updates-per-step", type=int, default=1)
    p.add_argument("--min-replay-size", type=int, default=8192)
    p.add_argument("--max-replay-size", type=int, default=None)
    a = p.parse_args(argv)
    out = run_brax_sac(
        a.env, a.num_timesteps, a.num_envs, a.batch_size, a.grad_updates_per_step,
        episode_length=a.episode_length, seed=a.seed, min_replay_size=a.min_replay_size,
        max_replay_size=a.max_replay_size, num_evals=a.num_evals, num_eval_envs=a.num_eval_envs,
    )
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
