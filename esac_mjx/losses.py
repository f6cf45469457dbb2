"""Pure loss functions: REDQ TD target, Q-weighted generative policy loss (both candidate
modes), bootstrap masks, temperature, and the Gaussian SAC losses. The critic read-outs they
use (pairs, pair-min Q) live beside the critics, in `critics`."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from esac_mjx.backbones import Generative, gaussian, sample_heads
from esac_mjx.config import ESACConfig
from esac_mjx.critics import apply_all, critic_pairs, pair_min_q, take_heads
from esac_mjx.networks import CriticNet
from esac_mjx.types import Params


def importance_weights(q: jax.Array, alpha: jax.Array, c: float) -> jax.Array:
    """w_i = softmax_i(c q_i / alpha) over the last axis (the candidates)."""
    return jax.nn.softmax(c * q / alpha, axis=-1)


def redq_target(q_next: jax.Array, subset: jax.Array, reward: jax.Array, terminal: jax.Array,
                reward_scale: float, gamma: float) -> jax.Array:
    """y = reward_scale r + gamma (1 - terminal) min_{i in subset} Qbar_i(s', a');
    q_next: (C, B)."""
    return reward_scale * reward + gamma * (1.0 - terminal) * jnp.min(q_next[subset], axis=0)


def target_pessimism(q_next: jax.Array, subset: jax.Array, terminal: jax.Array,
                     gamma: float) -> jax.Array:
    """How far the target's min over the subset sits below the critics' mean, as it enters y:
    the batch mean of gamma (1 - terminal) (mean_i Qbar_i - min_{i in subset} Qbar_i)(s', a').
    Repeated every backup, a gap g pulls Q's level down by up to g / (1 - gamma), so a Q drift
    that follows it comes from the min, not from the returns."""
    gap = jnp.mean(q_next, axis=0) - jnp.min(q_next[subset], axis=0)
    return jnp.mean(gamma * (1.0 - terminal) * gap)


def redq_subset(key: jax.Array, num_critics: int, size: int) -> jax.Array:
    """`size` of the critics, at random; all of them, in order, where size >= num_critics (a
    min over all needs no draw: on a GPU the permutation is a sort every update)."""
    if size >= num_critics:
        return jnp.arange(num_critics)
    return jax.random.permutation(key, num_critics)[:size]


def bootstrap_mask(key: jax.Array, mode: str, p: float, num_heads: int, batch: int) -> jax.Array:
    """(K, B) multipliers of each head's per-sample loss."""
    if mode == "none":
        return jnp.ones((num_heads, batch))
    m = jax.random.bernoulli(key, p, (num_heads, batch)).astype(jnp.float32)
    if mode == "scalar":
        return jnp.broadcast_to(m.mean(axis=1, keepdims=True), (num_heads, batch))
    return m


def noise_entropy(log_alpha: jax.Array, action_dim: int, noise_scale: float) -> jax.Array:
    """Entropy of N(0, (noise_scale alpha)^2 I_d): d/2 log(2 pi e (noise_scale alpha)^2)."""
    log_std = math.log(noise_scale) + log_alpha
    return 0.5 * action_dim * (math.log(2 * math.pi * math.e) + 2.0 * log_std)


def alpha_loss(log_alpha: jax.Array, entropy: jax.Array, target_entropy: float) -> jax.Array:
    """-log_alpha * stop_grad(target - H): raises alpha while entropy is under target."""
    return -log_alpha * jax.lax.stop_gradient(target_entropy - entropy)


def critic_loss(critic_params: Params, critic_net: CriticNet, s: jax.Array, a: jax.Array,
                y: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Sum over critics of each critic's MSE to the shared target y; also returns Q (C, B)."""
    q = apply_all(critic_net, critic_params, s, a)
    return jnp.sum(jnp.mean((q - y[None]) ** 2, axis=1)), q


def generative_policy_loss(policy_params: Params, *, cfg: ESACConfig, gen: Generative, policy_net,
                           critic_net, critic_params: Params, s: jax.Array, alpha: jax.Array,
                           key: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Q-weighted denoising / flow-matching loss, averaged over batch and heads (docs/algorithm.md).
    Candidates come from the (stop-gradient) online heads, weights from each head's critic pair."""
    K, B, M = cfg.num_heads, s.shape[0], cfg.num_mc
    pairs = critic_pairs(cfg)
    frozen = jax.lax.stop_gradient(policy_params)
    k_cand, k_time, k_eps, k_eps0, k_mask = jax.random.split(key, 5)
    time = gen.draw_time(k_time, (K, B))
    eps = jax.random.normal(k_eps, (K, B, M, policy_net.action_dim))

    # The scopes name the loss's parts in profiles (benchmarks.trace); they change no op.
    if cfg.policy_candidates == "policy":
        # s[:, None] broadcasts over the M draws (sample_heads): one state row per sample
        with jax.named_scope("candidates"):
            cands, _ = sample_heads(gen, policy_net, frozen, s[:, None], k_cand,
                                    (B, M, policy_net.action_dim))
        x = gen.noise(cands, time[..., None], eps)                       # (K, B, M, d)
        target = gen.target(cands, eps)
    else:  # "reverse": one noised point per state from head k's best-of-N action
        N = cfg.num_particles
        with jax.named_scope("candidates"):
            pool, _ = sample_heads(gen, policy_net, frozen, s[:, None], k_cand,
                                   (B, N, policy_net.action_dim))
        s_pool = jnp.broadcast_to(s[None, :, None], (K, B, N, s.shape[-1]))
        q_pool = pair_min_q(critic_net, critic_params, pairs, s_pool, pool)
        best = jnp.take_along_axis(pool, jnp.argmax(q_pool, -1)[..., None, None], axis=2)[:, :, 0]
        x_t = gen.noise(best, time, jax.random.normal(k_eps0, best.shape))  # (K, B, d)
        cands = gen.invert(x_t[:, :, None], time[..., None], eps)         # (K, B, M, d)
        target = gen.target(cands, eps)
        x = x_t

    s_c = jnp.broadcast_to(s[None, :, None], (K, B, M, s.shape[-1]))
    with jax.named_scope("weights"):
        q = pair_min_q(critic_net, critic_params, pairs, s_c, jax.lax.stop_gradient(cands))
        w = jax.lax.stop_gradient(importance_weights(q, alpha, cfg.weight_temperature))
    with jax.named_scope("fit"):
        err = fit_error(policy_net, policy_params, x, time, s, target)  # (K, B, M)
    per_sample = jnp.sum(w * err, axis=-1)                               # (K, B)
    mask = bootstrap_mask(k_mask, cfg.bootstrap, cfg.bootstrap_p, K, B)
    per_head = jnp.mean(mask * per_sample, axis=1)
    ent_w = -jnp.sum(w * jnp.log(w + 1e-12), axis=-1).mean()
    # The candidates' spread per state and their share at the action bounds: a self-fit whose
    # spread has collapsed no longer feels Q's pull (its weights go flat) and can drift to |a| = 1.
    spread = jnp.std(cands, axis=-2).mean()
    saturated = jnp.mean(jnp.abs(cands) > 0.99)
    return jnp.mean(per_head), {"policy_loss_per_head": per_head, "weight_entropy": ent_w,
                                "candidate_std": spread, "candidate_saturation": saturated}


def fit_error(policy_net, params: Params, x: jax.Array, time: jax.Array, s: jax.Array,
              target: jax.Array) -> jax.Array:
    """The fit's squared error (K, B, M) of every head's prediction at x, (K, B, M, d) for the
    candidates or (K, B, d) for reverse's one point per state (its M targets share it), at
    time (K, B) and states s (B, obs), against target (K, B, M, d)."""
    per_candidate = x.ndim == target.ndim
    # a (K, B, ...) quantity broadcast over each state's M candidates where x has them
    rows = (lambda a: a[:, :, None]) if per_candidate else (lambda a: a)
    t_in = jnp.broadcast_to(rows(time), x.shape[:-1])
    s_in = jnp.broadcast_to(rows(s[None]), x.shape[:-1] + s.shape[-1:])
    pred = jax.vmap(policy_net.apply)(params, x, t_in, s_in)
    pred = pred if per_candidate else pred[:, :, None]
    return jnp.sum((pred - target) ** 2, axis=-1)


def sac_actor_loss(policy_params: Params, *, policy_net, critic_net, critic_params: Params,
                   s: jax.Array, alpha: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """E[alpha log pi(a|s) - min(Q_0, Q_1)(s, a)], a reparameterised; returns (loss, log pi).
    policy_params is stacked with a single head."""
    mean, log_std = jax.vmap(policy_net.apply, in_axes=(0, None))(policy_params, s)
    a, logp = gaussian.sample(mean[0], log_std[0], key)
    q = apply_all(critic_net, take_heads(critic_params, jnp.arange(2)), s, a)
    return jnp.mean(alpha * logp - jnp.min(q, axis=0)), logp
