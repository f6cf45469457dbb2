"""The host loop around a Trainer, as Brax's `brax.training.agents.sac.train` call: epochs,
evaluation after each, diagnostics, checkpoints and progress_fn. Everything per step runs in the
trainer's compiled epochs; this only sequences them."""
from __future__ import annotations

import inspect
import math
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from esac_mjx import brax_compat, checkpoint, diagnostics, hosts
from esac_mjx.config import ESACConfig
from esac_mjx.train import Trainer, TrainState, make_train, params_of, policy_factory, seed_keys
from esac_mjx.validation import check_memory

Metrics = dict[str, Any]


def train(environment: Any, num_timesteps: int, episode_length: int = 1000, *,
          config: ESACConfig | None = None, num_envs: int = 5, num_seeds: int = 1, seed: int = 0,
          num_evals: int = 10, num_eval_envs: int = 10, eval_env: Any = None,
          progress_fn: Callable[[int, Metrics], None] | None = None,
          checkpoint_logdir: str | None = None, restore_checkpoint_path: str | None = None,
          checkpoint_keep: int = 3, checkpoint_replay: bool = True,
          learning_rate: float | None = None, discounting: float | None = None,
          reward_scaling: float | None = None, batch_size: int | None = None,
          grad_updates_per_step: int | None = None, tau: float | None = None,
          max_replay_size: int | None = None, min_replay_size: int | None = None,
          wrap_env: bool = True, wrap_env_fn: Callable | None = None, action_repeat: int = 1,
          randomization_fn: Callable | None = None, normalize_observations: bool | None = None,
          deterministic_eval: bool = True, max_devices_per_host: int | None = None,
          obs_key: str | None = None, native_metrics: bool | None = None, **unsupported: Any
          ) -> tuple[Callable, dict[str, Any], Metrics]:
    """`brax.training.agents.sac.train`'s call -> (make_policy, params, metrics); params keep the
    seed axis. Every argument is checked before anything compiles.

    Brax's arguments keep Brax's meaning (esac_mjx.brax_compat says how each one maps, and where
    the two differ); left as None, a mapped one keeps the config's value, so the defaults are
    esac-mjx's (config default: ESACConfig(), the paper protocol). A value given both as a Brax
    keyword and in `config` takes the keyword's; that effective config (`make_policy.config`) is
    what checkpoints record. min_replay_size -> warmup_steps: Brax prefills its buffer by acting
    with the freshly initialised policy; here those first steps take uniform random actions.
    deterministic_eval defaults to True (Brax: False), the paper's evaluation protocol.
    normalize_observations -> config normalize_observations: as Brax's, and the returned params
    then carry the statistics under "normalizer" (Brax: the first of its params pair), which
    make_policy applies itself.
    progress_fn(step, metrics) gets Brax's keys at step 0 (when num_evals > 1) and after each of
    the max(num_evals - 1, 1) epochs; the last metrics are returned. Brax's arguments with no
    meaning here (network_factory, ...) are refused by name.

    Not Brax's: `config`, `num_seeds` (a vmapped seed axis; seed i is the run of seed + i),
    `obs_key` (the array of dict observations, default 'state'), `checkpoint_keep` and
    `checkpoint_replay`. With `checkpoint_logdir` the whole train state is saved after each
    epoch (the last `checkpoint_keep`; without the replay buffer if `checkpoint_replay` is False);
    `restore_checkpoint_path` continues such a run exactly (Brax's restores the policy only).
    `native_metrics=True` is esac-train's reporting: num_evals epochs each followed by one
    evaluation, none at step 0, and the trainer's own metric dict (numpy arrays with a seed axis,
    as metrics.jsonl has them) for progress_fn and the return; None (default): True when
    progress_fn is the method of an object that asks for it (`RunLog.native_metrics`)."""
    brax_compat.refuse(unsupported, [p for p in inspect.signature(train).parameters
                                     if p != "unsupported"])
    native_metrics = brax_compat.wants_native(native_metrics, progress_fn)
    plan = brax_compat.plan(
        environment, eval_env, config=config, num_timesteps=num_timesteps,
        episode_length=episode_length, num_envs=num_envs, num_eval_envs=num_eval_envs,
        num_evals=num_evals, num_seeds=num_seeds, seed=seed, progress=progress_fn is not None,
        native=native_metrics, action_repeat=action_repeat, wrap_env=wrap_env,
        wrap_env_fn=wrap_env_fn, randomization_fn=randomization_fn, obs_key=obs_key,
        max_devices_per_host=max_devices_per_host,
        brax=dict(learning_rate=learning_rate, discounting=discounting,
                  reward_scaling=reward_scaling, batch_size=batch_size,
                  grad_updates_per_step=grad_updates_per_step, tau=tau,
                  max_replay_size=max_replay_size, min_replay_size=min_replay_size,
                  normalize_observations=normalize_observations))
    cfg, num_timesteps, episode_length = plan.config, plan.num_timesteps, plan.episode_length
    sizes = dict(num_envs=num_envs, episode_length=episode_length, num_timesteps=num_timesteps,
                 num_eval_envs=num_eval_envs)
    named = (isinstance(environment, str) and isinstance(eval_env, (str, type(None)))
             and wrap_env_fn is None and randomization_fn is None)
    key = ((environment, eval_env, action_repeat, wrap_env, obs_key, deterministic_eval, cfg,
            tuple(sizes.items())) if named else None)
    trainer, make_policy, evaluator = _reusable(
        key, lambda: _build(cfg, plan.env, plan.eval_env, deterministic_eval, **sizes))
    check_memory(trainer, num_seeds)
    meta = checkpoint.run_meta(cfg, environment, num_envs, episode_length, num_seeds, seed,
                               num_timesteps, trainer.obs_dim, trainer.action_dim)
    ts = trainer.init(seed_keys(seed, num_seeds), brax_compat.local_devices(max_devices_per_host))

    def report(native: Metrics | None, ep: int) -> Metrics:
        """What progress_fn gets: the trainer's metrics, or Brax's with their own evaluation (on
        the trainer's evaluation keys: with deterministic_eval, the same episodes)."""
        if native_metrics:
            return native
        ev = evaluator(params_of(trainer, ts), _eval_keys(seed, num_seeds, ep))
        return brax_compat.brax_metrics(ev, native, num_seeds, plan.env_step_scale)

    init_critic = jax.tree_util.tree_map(jnp.copy, ts.seeds.agent.critic)  # before donation
    epoch_len = math.ceil(trainer.num_iterations / plan.num_epochs)
    num_epochs = math.ceil(trainer.num_iterations / epoch_len)
    start_epoch = 0
    if restore_checkpoint_path:
        ts, start_epoch = checkpoint.restore(restore_checkpoint_path, ts, meta)
    manager = (checkpoint.manager(checkpoint_logdir, checkpoint_keep, checkpoint_replay)
               if checkpoint_logdir else None)
    metrics: Metrics = {}
    if plan.step0_eval and start_epoch == 0:  # Brax's first call: the untrained policy
        progress_fn(0, report(None, num_epochs))  # (a key stream no epoch uses)
    t_start = time.time()
    try:
        for ep in range(start_epoch, num_epochs):
            length = min(epoch_len, trainer.num_iterations - ep * epoch_len)
            metrics, ts = _run_epoch(trainer, ts, length, ep, seed, num_seeds, t_start,
                                     evaluate=native_metrics)
            if trainer.probe_ready(ts):
                d = trainer.diagnose(ts, init_critic, trainer.probe_batch(ts),
                                     _eval_keys(seed + 7, num_seeds, ep))
                metrics.update({k: np.asarray(v) for k, v in hosts.to_host(d).items()})
            if metrics["nonfinite"]:
                raise FloatingPointError(
                    f"non-finite {metrics['nonfinite']} in epoch {ep} (first at env step "
                    f"{metrics['first_nonfinite_env_step']}); training stopped, the last good "
                    f"checkpoint (if any) is kept untouched")
            if manager is not None:
                checkpoint.save(manager, ep + 1, ts, meta, params_of(trainer, ts), metrics=metrics)
            if progress_fn is not None or ep == num_epochs - 1:
                metrics = report(metrics, ep)
            if progress_fn is not None:
                progress_fn(int(ts.env_steps) * plan.env_step_scale, metrics)
    finally:
        if manager is not None:
            manager.close()
    if not metrics and restore_checkpoint_path:
        # Restored at the end (a run stopped after its last checkpoint, before its caller had the
        # metrics): the last epoch's evaluation again, on that epoch's own key stream.
        metrics = _evaluation(trainer, ts, num_epochs - 1, seed, num_seeds, native_metrics)
        metrics = report(metrics, num_epochs - 1)
    return make_policy, hosts.to_host(params_of(trainer, ts)), metrics


# The trainers of the last few train() calls whose envs were given by name (built here, so no
# caller can change them between calls): a repeated call with the same arguments (the next seed
# of a sweep, a resume, a notebook cell run again) reuses their compiled programs instead of
# tracing and compiling them again.
_REUSABLE: dict[tuple, tuple[Trainer, Callable, Any]] = {}
_REUSABLE_MAX = 4


def _reusable(key: tuple | None, build: Callable[[], tuple[Trainer, Callable, Any]]
              ) -> tuple[Trainer, Callable, Any]:
    if key is None:
        return build()
    built = _REUSABLE.pop(key, None) or build()
    _REUSABLE[key] = built  # the most recent last
    while len(_REUSABLE) > _REUSABLE_MAX:
        _REUSABLE.pop(next(iter(_REUSABLE)))
    return built


def _build(cfg: ESACConfig, env: Any, eval_env: Any, deterministic_eval: bool,
           **sizes: int) -> tuple[Trainer, Callable, Any]:
    """A trainer, its make_policy (carrying the effective config) and Brax's evaluator."""
    trainer = make_train(cfg, env, eval_env=eval_env, **sizes)
    make_policy = policy_factory(trainer)
    make_policy.config = cfg
    return trainer, make_policy, brax_compat.Evaluator(trainer, make_policy, deterministic_eval)


def _evaluation(trainer: Trainer, ts: TrainState, ep: int, seed: int, num_seeds: int,
                evaluate: bool = True) -> Metrics:
    """Step counters and epoch `ep`'s evaluation (on that epoch's own key stream); not
    `evaluate`: the counters alone (Brax's metrics come from Brax's own evaluation)."""
    out = {"epoch": ep, "env_steps": int(ts.env_steps), "grad_steps": int(ts.grad_steps)}
    if evaluate:
        returns, lengths = hosts.to_host(
            trainer.evaluate_stats(ts, _eval_keys(seed, num_seeds, ep)))
        out.update(eval_return_mean=returns.mean(axis=1), eval_return_std=returns.std(axis=1),
                   eval_episode_length=lengths.mean(axis=1))
    return out


def _run_epoch(trainer: Trainer, ts: TrainState, length: int, ep: int, seed: int, num_seeds: int,
               t_start: float, evaluate: bool) -> tuple[Metrics, TrainState]:
    """One compiled epoch, then evaluation (if `evaluate`) and host-side metrics."""
    t0 = time.time()
    g0 = int(ts.grad_steps)
    ts, m = trainer.epoch(ts, length)
    m = hosts.to_host(m)
    dt = time.time() - t0
    metrics = {k: np.asarray(v) for k, v in m.items()}
    first_bad = int(np.min(metrics.pop("first_nonfinite_iter")))
    metrics.update(_evaluation(trainer, ts, ep, seed, num_seeds, evaluate))
    metrics.update({
        "env_steps_per_s": length * trainer.num_envs / dt,
        "updates_per_s": (int(ts.grad_steps) - g0) / dt,
        "epoch_time_s": dt, "wall_time_s": time.time() - t_start,
    })
    bad = diagnostics.nonfinite_report(metrics)
    if not bool(np.all(metrics.pop("params_finite"))):
        bad.append("params")
    metrics["nonfinite"] = bad
    metrics["first_nonfinite_env_step"] = (
        int(ts.env_steps) - (length - first_bad - 1) * trainer.num_envs
        if first_bad < length else None)
    return metrics, ts


def _eval_keys(seed: int, num_seeds: int, epoch: int) -> jax.Array:
    # A stream of its own, so evaluating never changes what training draws.
    return jnp.stack([jax.random.fold_in(jax.random.PRNGKey(10_000_019 + seed + i), epoch)
                      for i in range(num_seeds)])
