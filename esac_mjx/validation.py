"""Argument checks that run before anything is compiled; each error names the value and what is allowed."""
from __future__ import annotations

from typing import Any

from esac_mjx import envs
from esac_mjx.config import ESACConfig


def _int_at_least(name: str, value: Any, low: int) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise ValueError(f"{name}={value!r} must be an integer >= {low}")


def check_train_args(*, environment: Any, num_timesteps: int, num_envs: int, episode_length: int,
                     num_seeds: int, num_evals: int, num_eval_envs: int, config: ESACConfig) -> None:
    if isinstance(environment, str) and environment not in envs.known_envs():
        raise ValueError(f"unknown environment {environment!r}; known environments: {envs.known_envs()}")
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
