"""What makes `esac_mjx.train` a drop-in for `brax.training.agents.sac.train` (brax 0.14): its
keyword arguments mapped onto the config, the ones with no meaning here refused by name, the
env prepared as Brax's training wrappers would (action repeat, domain randomisation; a
`wrap_env_fn` or an already-wrapped env taken apart, because the trainer vmaps, limits episodes
and auto-resets itself, keeping each true next observation), and the trainer's metrics reported
under Brax's keys.

Where the meaning differs from Brax's:
- defaults are esac-mjx's (a mapped keyword left None keeps the config's value): e.g. num_envs 5,
  num_eval_envs 10, deterministic_eval True (the paper's evaluation protocol; Brax: False);
- learning_rate sets config lr, from which the rate still decays linearly to lr_final;
- min_replay_size -> warmup_steps: uniform random actions until then (Brax acts with the freshly
  initialised policy to prefill), and no gradient step before;
- restore_checkpoint_path resumes a whole run saved by checkpoint_logdir (Brax: policy only);
- training/sps is env steps per second of one seed (seeds run side by side);
- randomization_fn: each episode draws one of the num_envs randomised models at its reset
  (Brax: env slot i keeps model i), see envs.DomainRandomization;
- action repeat ends the step if any repeated step ended the episode (Brax: the last one's);
- normalize_observations: the statistics ride in params["normalizer"] (Brax: a
  (normalizer_params, policy_params) pair)."""
from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from esac_mjx import envs
from esac_mjx.config import ESACConfig
from esac_mjx.evaluation import episode_stats

# Brax SAC argument -> the config field it sets.
TO_CONFIG = {"learning_rate": "lr", "discounting": "gamma", "reward_scaling": "reward_scale",
             "batch_size": "batch_size", "grad_updates_per_step": "updates_per_step", "tau": "tau",
             "max_replay_size": "buffer_size", "min_replay_size": "warmup_steps",
             "normalize_observations": "normalize_observations"}
# Brax arguments with no meaning here -> what to use instead.
REFUSED = {
    "network_factory": "esac-mjx builds its own ensemble of generative policies and critics; set "
                       "them through config=ESACConfig(backbone=..., num_heads=..., hidden=..., "
                       "critic_hidden=..., activation=...)",
    "policy_params_fn": "pass progress_fn, or checkpoint_logdir to save the params each epoch",
    "save_checkpoint_path": "use checkpoint_logdir",
    "num_resets_per_eval": "restarts come from a pool of reset states: config reset_pool_size",
    "run_evals": "evaluations come after each epoch; num_evals sets how many",
    "learning_rate_schedule": "the rate decays linearly from config lr to config lr_final",
}
PPO_ONLY = ("unroll_length", "num_minibatches", "num_updates_per_batch", "entropy_cost",
            "clipping_epsilon", "gae_lambda", "normalize_advantage", "vf_loss_coefficient",
            "max_grad_norm", "num_eval_envs_per_device", "restore_params", "restore_value_fn")


def effective_config(config: ESACConfig | None, **brax: Any) -> ESACConfig:
    """`config` (default ESACConfig()) with every Brax keyword that is not None written over its
    field (the keyword wins, as a preset's overrides do), validated."""
    cfg = config or ESACConfig()
    unknown = set(brax) - set(TO_CONFIG)
    if unknown:
        raise TypeError(f"not Brax keywords with a config field: {sorted(unknown)}")
    changes = {TO_CONFIG[k]: v for k, v in brax.items() if v is not None}
    return cfg.replace(**changes).validate()


def refuse(extra: dict[str, Any], accepted: list[str]) -> None:
    """Raise for keyword arguments `train` does not take: those of Brax's SAC (or its other
    trainers) that mean nothing here, naming what to use instead; else a TypeError."""
    for name in extra:
        if name in REFUSED:
            raise ValueError(f"{name}= has no meaning in esac-mjx: {REFUSED[name]}")
        if name in PPO_ONLY:
            raise ValueError(f"{name}= is an argument of Brax's PPO, not of its SAC; esac-mjx "
                             f"trains off-policy as SAC does (its knobs are ESACConfig fields)")
    if extra:
        raise TypeError(f"train() got unexpected keyword argument(s) {sorted(extra)}; it takes "
                        f"Brax SAC's arguments and its own: {accepted}")


def check_args(*, action_repeat: int, max_devices_per_host: Any, wrap_env: bool,
               randomization_fn: Any, wrap_env_fn: Any) -> None:
    """The Brax-only arguments' own checks (the rest are check_train_args')."""
    for name, v in (("action_repeat", action_repeat),
                    ("max_devices_per_host", max_devices_per_host)):
        if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
            raise ValueError(f"{name}={v!r} must be an integer >= 1")
    if not wrap_env and (randomization_fn is not None or wrap_env_fn is not None):
        what = "randomization_fn" if randomization_fn is not None else "wrap_env_fn"
        raise ValueError(f"{what} is given but wrap_env=False: Brax would not use it either; "
                         "pass wrap_env=True (the default) or leave it out")


def wants_native(native_metrics: bool | None, progress_fn: Any) -> bool:
    """`native_metrics`, or when None whether progress_fn's object asks for the trainer's own
    metrics (`native_metrics = True`, as esac-train's RunLog does). Process 0's answer holds for
    every process: only it logs (the others pass no progress_fn), and all must run the same
    epochs and evaluations."""
    if native_metrics is None:
        native_metrics = bool(getattr(getattr(progress_fn, "__self__", None), "native_metrics",
                                      False))
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils
            native_metrics = bool(multihost_utils.broadcast_one_to_all(np.int32(native_metrics)))
    return bool(native_metrics)


def local_devices(max_devices_per_host: int | None) -> list | None:
    """The devices the seeds are sharded over: at most `max_devices_per_host` of each host's."""
    if max_devices_per_host is None:
        return None
    by_host: dict[int, list] = {}
    for d in jax.devices():
        by_host.setdefault(d.process_index, []).append(d)
    return [d for h in sorted(by_host) for d in by_host[h][:max_devices_per_host]]


# ---------------------------------------------------------------- env preparation
_OUTER = ("AutoResetWrapper", "BraxAutoResetWrapper", "EpisodeWrapper", "EvalWrapper")
_BATCHING = ("VmapWrapper", "DomainRandomizationVmapWrapper", "BraxDomainRandomizationVmapWrapper")


def _is(layer: Any, names: tuple[str, ...]) -> bool:
    """Brax's and Playground's training wrappers, matched by class and defining module."""
    mod = type(layer).__module__
    return type(layer).__name__ in names and (mod.startswith("brax.") or
                                              mod.startswith("mujoco_playground."))


def unwrap_training(env: Any, action_repeat: int) -> Any:
    """The per-env env inside Brax's / Playground's training wrappers (vmap, episode, auto-reset),
    whose work the trainer does itself; `env` as it is when it has no vmap layer. Refuses layers
    it cannot take apart: a wrapper of batches (outside the vmap) it does not know, a domain
    randomisation already applied, an action repeat other than `action_repeat`."""
    chain, e = [], env
    while e is not None and len(chain) < 64:
        chain.append(e)
        e = e.__dict__.get("env") if hasattr(e, "__dict__") else None
    batching = [i for i, layer in enumerate(chain) if _is(layer, _BATCHING)]
    if not batching:
        return env
    b = batching[0]
    unknown = [type(layer).__name__ for layer in chain[:b] if not _is(layer, _OUTER)]
    if unknown:
        raise ValueError(
            f"the env is already wrapped for Brax training and {unknown} sit(s) outside its vmap "
            f"layer, acting on batches: esac-mjx vmaps, limits episodes and auto-resets itself "
            f"(keeping each true next observation), so it takes such envs apart and cannot keep "
            f"those. Wrap the unbatched env instead and pass that one")
    if type(chain[b]).__name__ != "VmapWrapper":
        raise ValueError("the env is already wrapped with domain randomisation; pass the env "
                         "before wrapping and randomization_fn=..., which esac-mjx applies itself")
    for layer in chain[:b]:
        repeat = getattr(layer, "action_repeat", None) if _is(layer, ("EpisodeWrapper",)) else None
        if repeat is not None and repeat != action_repeat:
            raise ValueError(f"the env's EpisodeWrapper repeats actions {repeat} times but "
                             f"action_repeat={action_repeat}; pass action_repeat={repeat}")
    return chain[b].env


def prepare_env(environment: Any, *, episode_length: int, action_repeat: int, wrap_env: bool,
                wrap_env_fn: Callable | None, randomization_fn: Callable | None,
                num_models: int, key: jax.Array, obs_key: str | None) -> Any:
    """The env the trainer steps, per env, with no time limit or auto-reset of its own: Brax's
    `wrap_env_fn` (or Brax's own wrap) replaced by the trainer's vmap, time limit and restarts,
    then action repeat and domain randomisation as Brax applies them."""
    env = environment
    if wrap_env and wrap_env_fn is not None:
        # Run it to see what it builds; every layer it may add is the trainer's own work.
        env = wrap_env_fn(envs.make_env(env, obs_key=obs_key) if isinstance(env, str) else env,
                          episode_length=episode_length, action_repeat=action_repeat,
                          randomization_fn=None)
    env = envs.make_env(unwrap_training(env, action_repeat), obs_key=obs_key)
    if randomization_fn is not None:
        env = envs.DomainRandomization(env, randomization_fn, key, num_models)
    if action_repeat > 1:
        env = envs.ActionRepeat(env, action_repeat)
    return env


# ---------------------------------------------------------------- evaluation and metrics
class Evaluator:
    """One episode in each of num_eval_envs envs per seed with `make_policy(params_i,
    deterministic)` (Brax's evaluation, `deterministic_eval`), returning returns and lengths."""

    def __init__(self, trainer: Any, make_policy: Callable, deterministic: bool):
        env, n, length = trainer.eval_env, trainer.num_eval_envs, trainer.episode_length

        def one(params, key):
            policy = make_policy(params, deterministic=deterministic)
            return episode_stats(lambda obs, k: policy(obs, k)[0], env, n, length, key)

        self._run = jax.jit(jax.vmap(one))

    def __call__(self, params: dict[str, Any], keys: jax.Array) -> dict[str, Any]:
        t0 = time.time()
        ret, steps = jax.device_get(self._run(params, np.asarray(keys)))
        return {"returns": np.asarray(ret), "lengths": np.asarray(steps), "time": time.time() - t0}


# Trainer metrics that Brax names otherwise (value scaled by the action repeat where it counts
# env steps); the rest go under training/<name>. eval_return_* come from the evaluator instead;
# the non-finite report never reaches progress_fn (train raises first).
_RENAMED = {"env_steps_per_s": "training/sps", "wall_time_s": "training/walltime"}
_PER_ENV_STEP = ("env_steps_per_s", "env_steps")
_DROPPED = ("eval_return_mean", "eval_return_std", "eval_episode_length", "nonfinite",
            "first_nonfinite_env_step")


def brax_metrics(evaluation: dict[str, Any], native: dict[str, Any] | None, num_seeds: int,
                 action_repeat: int = 1) -> dict[str, Any]:
    """Brax's metric dict: eval/episode_reward(_std), eval/avg_episode_length (in env steps, as
    Brax counts them under action repeat), training/sps, training/walltime and training/<name>
    for every other trainer metric (losses, alpha, Q statistics, diag_*, TIDE's). With one seed
    each value is a Python float; with more, a float array with a leading seed axis."""
    ret, lengths = evaluation["returns"], evaluation["lengths"] * action_repeat
    out: dict[str, Any] = {
        "eval/episode_reward": ret.mean(1), "eval/episode_reward_std": ret.std(1),
        "eval/avg_episode_length": lengths.mean(1), "eval/std_episode_length": lengths.std(1),
        "eval/epoch_eval_time": evaluation["time"],
    }
    for k, v in (native or {}).items():
        if k in _DROPPED:
            continue
        name, a = _RENAMED.get(k, "training/" + k), np.asarray(v)
        if a.dtype.kind not in "fiub":
            raise TypeError(f"metric {name!r} is not numeric: {v!r}")
        out[name] = a.astype(np.float64) * (action_repeat if k in _PER_ENV_STEP else 1)
    return {k: _per_seed(v, num_seeds) for k, v in out.items()}


def _per_seed(value: Any, num_seeds: int) -> Any:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0 or a.shape[0] != num_seeds:
        a = np.broadcast_to(a, (num_seeds,) + a.shape).copy()  # shared by every seed
    if num_seeds == 1:
        return float(a[0]) if a.ndim == 1 else a[0]
    return a


def num_epochs_of(num_evals: int) -> int:
    """Brax's count: num_evals evaluations, the first at step 0 (when num_evals > 1), so
    max(num_evals - 1, 1) training epochs."""
    return max(num_evals - 1, 1)


def agent_steps(n: int, action_repeat: int) -> int:
    """Env steps as Brax counts them (physics-env steps) -> steps of the action-repeated env."""
    return math.ceil(n / action_repeat)


@dataclasses.dataclass
class Plan:
    """A Brax-style call resolved: the effective config, the envs the trainer steps, and the
    counts in its units (steps of the action-repeated env; epochs)."""
    config: ESACConfig
    env: Any
    eval_env: Any
    num_timesteps: int
    episode_length: int
    num_epochs: int
    step0_eval: bool
    env_step_scale: int     # Brax's env steps per trainer env step (the action repeat)


def plan(environment: Any, eval_env: Any, *, config: ESACConfig | None, brax: dict[str, Any],
         num_timesteps: int, episode_length: int, num_envs: int, num_eval_envs: int,
         num_evals: int, num_seeds: int, seed: int, progress: bool, native: bool,
         action_repeat: int, wrap_env: bool, wrap_env_fn: Callable | None,
         randomization_fn: Callable | None, obs_key: str | None,
         max_devices_per_host: int | None) -> Plan:
    """Check every argument (before anything is built or compiled) and prepare the envs."""
    from esac_mjx.validation import check_train_args

    check_args(action_repeat=action_repeat, max_devices_per_host=max_devices_per_host,
               wrap_env=wrap_env, randomization_fn=randomization_fn, wrap_env_fn=wrap_env_fn)
    cfg = effective_config(config, **brax)
    check_train_args(environment=environment, num_timesteps=num_timesteps, num_envs=num_envs,
                     episode_length=episode_length, num_seeds=num_seeds, num_evals=num_evals,
                     num_eval_envs=num_eval_envs, config=cfg)
    scale = 1 if native else action_repeat
    episode_length = agent_steps(episode_length, scale)
    k_env, k_eval = jax.random.split(jax.random.PRNGKey(seed))
    prep = dict(episode_length=episode_length, action_repeat=action_repeat, wrap_env=wrap_env,
                wrap_env_fn=wrap_env_fn, randomization_fn=randomization_fn, obs_key=obs_key)
    env = prepare_env(environment, num_models=num_envs, key=k_env, **prep)
    ev_env = prepare_env(eval_env if eval_env is not None else environment,
                         num_models=num_eval_envs, key=k_eval, **prep)
    return Plan(cfg, env, ev_env, agent_steps(num_timesteps, scale), episode_length,
                num_evals if native else num_epochs_of(num_evals),
                not native and progress and num_evals > 1, scale)
