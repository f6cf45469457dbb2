"""Brax-style inference functions: `make_policy(params, deterministic=False)` of a trained
agent, the seed slice of params with a seed axis, and the observations as the networks see
them (normalised where the run keeps observation statistics)."""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from esac_mjx import normalization


def seed_slice(params: dict[str, Any], i: int) -> dict[str, Any]:
    """Seed i's slice of params with a leading seed axis (what `train` returns), for
    `make_policy`: `make_policy(seed_slice(params, i))`."""
    n = np.shape(params["log_alpha"])
    if len(n) != 1:
        raise ValueError(f"params have no seed axis (log_alpha has shape {n}); they are already "
                         "one seed's")
    if not -n[0] <= i < n[0]:
        raise ValueError(f"seed index {i} is out of range for {n[0]} seed(s)")
    return jax.tree_util.tree_map(lambda x: x[i], params)


def observe(stats: normalization.RunningStats | None, obs: jax.Array) -> jax.Array:
    """obs as policies and critics take it: normalised with `stats` (not clipped, as Brax's SAC
    does it), or untouched, with no op at all, where there are none (normalize_observations off:
    the computation is exactly the one without normalisation)."""
    return obs if stats is None else normalization.normalize(obs, stats)


def stats_of(params: dict[str, Any]) -> normalization.RunningStats | None:
    """The observation statistics in `params` (a normalize_observations run's, as a pytree or as
    restored from a checkpoint, a dict), or None."""
    stats = params.get("normalizer")
    if stats is None or isinstance(stats, normalization.RunningStats):
        return stats
    return normalization.RunningStats(**stats)


def _one_seed(params: dict[str, Any]) -> dict[str, Any]:
    """params of one seed: as given, or the only slice of a seed axis of 1."""
    n = np.shape(params["log_alpha"])
    if len(n) == 0:
        return params
    if n != (1,):
        raise ValueError(f"params hold {n[0]} seeds; pick one with "
                         f"esac_mjx.seed_slice(params, i), 0 <= i < {n[0]}")
    return seed_slice(params, 0)


def policy_factory(trainer: Any) -> Callable:
    """Brax's make_inference_fn for a trainer (anything with an `agent`: train.Trainer)."""
    agent = trainer.agent
    normalizes = trainer.cfg.normalize_observations

    def make_policy(params: dict[str, Any], deterministic: bool = False):
        """policy(obs, key) -> (action, extras) of one seed's params: those `train` returned for
        num_seeds=1 as they are, or `seed_slice(params, i)` of several seeds. obs is (obs,) or
        (E, obs), raw: with normalize_observations the policy normalises it with the
        statistics in params["normalizer"] (those of the end of training).

        deterministic=True: the evaluation rule (Agent.deterministic_action). deterministic=False
        (Brax's default): training's acting rule with its exploration noise, all drawn from `key`
        (Agent.explore_action). A policy keeps no state between calls, so every call acts as
        training does with a fresh exploration state: TIDE's Pearson ring is empty (rho = 0: no
        disagreement bonus, candidates scored by mean_k Q_k), Thompson draws each observation's
        head anew. The Gaussian actor draws from its tanh-Gaussian (False) or takes tanh of its
        mean (True)."""
        p = _one_seed(params)
        stats = p.get("normalizer")
        if (stats is not None) != normalizes:
            raise ValueError(
                "params without 'normalizer' for a run with normalize_observations=True: pass "
                "the params train() returned, which carry the observation statistics"
                if normalizes else "params carry a 'normalizer' but this run does not normalise "
                "observations (normalize_observations=False): they are another run's")

        def policy(obs: jax.Array, key: jax.Array):
            single = obs.ndim == 1
            o = observe(stats, obs[None] if single else obs)
            if deterministic:
                a = agent.deterministic_action(p["policy"], p["critic"], o, key)
            else:
                a = agent.explore_action(p, o, key)
            return (a[0] if single else a), {}
        return policy

    return make_policy
