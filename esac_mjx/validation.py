"""Argument checks that run before anything is compiled; each error names the value and what is
allowed."""
from __future__ import annotations

import os
from typing import Any, Protocol

from esac_mjx import envs
from esac_mjx.config import ESACConfig
from esac_mjx.streams import STREAM_FLAG


class Sized(Protocol):
    """What the memory estimate reads of a trainer (train.Trainer has it all)."""
    agent: Any      # with init(key) -> AgentState
    capacity: int   # replay slots per seed
    obs_dim: int
    action_dim: int


def _int_at_least(name: str, value: Any, low: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise ValueError(f"{name}={value!r} must be an integer >= {low}")


def check_train_args(*, environment: Any, num_timesteps: int, num_envs: int, episode_length: int,
                     num_seeds: int, num_evals: int, num_eval_envs: int,
                     config: ESACConfig) -> None:
    if isinstance(environment, str):
        envs.check_name(environment)
    for name, value in (("num_timesteps", num_timesteps), ("num_envs", num_envs),
                        ("episode_length", episode_length), ("num_seeds", num_seeds),
                        ("num_evals", num_evals), ("num_eval_envs", num_eval_envs)):
        _int_at_least(name, value, 1)
    if num_evals > -(-num_timesteps // num_envs):
        raise ValueError(f"num_evals={num_evals} exceeds the number of env iterations "
                         f"({-(-num_timesteps // num_envs)} = ceil(num_timesteps / num_envs))")
    capacity = min(config.buffer_size, num_timesteps)
    if config.batch_size > max(capacity, num_envs):
        raise ValueError(f"batch_size={config.batch_size} is larger than the replay buffer "
                         f"(min(buffer_size={config.buffer_size}, num_timesteps={num_timesteps}))")


def needs_env_dims(config: ESACConfig) -> bool:
    """Whether check_env_dims can refuse this config (only then is the env worth building early)."""
    return config.fused_chain


def check_env_dims(config: ESACConfig, obs_dim: int, action_dim: int) -> None:
    """ValueError where the config cannot run on an env of these sizes."""
    if config.fused_chain:
        from esac_mjx import kernels_chain
        kernels_chain.check_dims(obs_dim, action_dim, config.time_embed_dim)


def check_backend(config: ESACConfig, backend: str, xla_flags: str | None = None) -> None:
    """ValueError where the config cannot train on `backend` (jax.default_backend()). Pallas'
    GPU interpreter runs the Mosaic kernels on a CPU for their tests, but not inside a training
    epoch, whose acting step is a conditional under the seed vmap."""
    if config.mosaic_sampling and backend != "gpu":
        raise ValueError(f"fused_kernel={config.fused_kernel!r} runs Hopper GPU kernels; this "
                         f"backend is {backend!r}: use fused_kernel='triton' (any backend) or "
                         "fused_sampling=False")
    flags = os.environ.get("XLA_FLAGS", "") if xla_flags is None else xla_flags
    if config.update_stream and backend == "gpu" and STREAM_FLAG not in flags.split():
        raise ValueError(f"update_stream={config.update_stream} needs XLA_FLAGS to hold "
                         f"{STREAM_FLAG} before jax starts (XLA_FLAGS is {flags!r}); without it "
                         "the updates would run on the one stream")


def estimate_bytes(trainer: Sized) -> dict[str, int]:
    """Per-seed device bytes of the replay buffer and of params + targets + Adam moments."""
    import jax

    from esac_mjx import replay

    shapes = jax.eval_shape(trainer.agent.init, jax.random.PRNGKey(0))
    state = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(shapes))
    return {"replay": replay.nbytes(trainer.capacity, trainer.obs_dim, trainer.action_dim),
            "agent": int(state)}


def check_memory(trainer: Sized, num_seeds: int, free_bytes: int | None = None) -> None:
    """Fail before allocating when buffer + params + optimizer states exceed the device's free
    memory (where JAX reports it), suggesting a smaller buffer_size or fewer seeds."""
    import jax

    if free_bytes is None:
        stats = jax.local_devices()[0].memory_stats() or {}
        if "bytes_limit" not in stats:
            return  # the CPU backend reports nothing
        free_bytes = stats["bytes_limit"] - stats.get("bytes_in_use", 0)
    # Seeds are sharded over the devices (hosts.seed_sharding): each holds its share.
    ndev = max(d for d in range(1, len(jax.devices()) + 1) if num_seeds % d == 0)
    num_seeds = num_seeds // ndev
    per_seed = estimate_bytes(trainer)
    need = num_seeds * sum(per_seed.values())
    if need > free_bytes:
        cap = trainer.capacity
        fit = max(0, int(free_bytes / num_seeds - per_seed["agent"]) * cap
                  // max(per_seed["replay"], 1))
        raise MemoryError(
            f"this run needs about {need / 2**30:.2f} GiB on each device ({num_seeds} seed(s) "
            f"per device x (replay {per_seed['replay'] / 2**30:.2f} GiB + agent "
            f"{per_seed['agent'] / 2**30:.3f} GiB)) but only {free_bytes / 2**30:.2f} GiB is "
            f"free; use buffer_size <= {fit} or fewer seeds")
