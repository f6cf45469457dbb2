"""DDPM backbone: the network predicts noise; ancestral sampling with x0 clipped at each step."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from esac_mjx.backbones.base import (
    ChainNet,
    Generative,
    PredictFn,
    Trajectory,
    plain_chain,
    tide_indices,
)
from esac_mjx.config import ESACConfig


def schedule(cfg: ESACConfig) -> tuple[jax.Array, jax.Array]:
    """betas and alpha_bar, indexed by the 0-based step n (built in float64: 1 - abar_0 = beta_0
    is ~8e-5 and loses 1e-4 relative precision in a float32 cumprod)."""
    betas = cfg.beta_scale * np.linspace(cfg.beta_min, cfg.beta_max, cfg.denoise_steps)
    return jnp.asarray(betas, jnp.float32), jnp.asarray(np.cumprod(1.0 - betas), jnp.float32)


def make(cfg: ESACConfig) -> Generative:
    T = cfg.denoise_steps
    b64 = cfg.beta_scale * np.linspace(cfg.beta_min, cfg.beta_max, T)
    a64 = np.cumprod(1.0 - b64)
    ap64 = np.concatenate([[1.0], a64[:-1]])
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    # Posterior q(x_{n} | x_{n+1}, x0) of the 0-based chain; variance 0 at the last call (n = 0).
    coef_x0 = f32(b64 * np.sqrt(ap64) / (1.0 - a64))
    coef_xt = f32((1.0 - ap64) * np.sqrt(1.0 - b64) / (1.0 - a64))
    post_std = f32(np.sqrt(b64 * (1.0 - ap64) / (1.0 - a64)))
    sqrt_ab, sqrt_1mab = f32(np.sqrt(a64)), f32(np.sqrt(1.0 - a64))
    points = tide_indices(cfg)
    unroll = cfg.chain_scan_unroll

    def predict_x0(x, n, eps):
        return jnp.clip((x - sqrt_1mab[n] * eps) / sqrt_ab[n], -1.0, 1.0)

    ns = jnp.arange(T - 1, -1, -1)  # the calls' 0-based steps, in order; the network sees n

    def run(net: ChainNet, key: jax.Array, shape: tuple[int, ...]):
        k0, kz = jax.random.split(key)
        x = 0.5 * jax.random.normal(k0, shape)

        def step(x, inp):
            n, k, row = inp
            tn = n.astype(x.dtype)
            eps = net.predict(x, tn, row)
            mean = coef_x0[n] * predict_x0(x, n, eps) + coef_xt[n] * x
            x_new = mean + post_std[n] * jax.random.normal(k, shape)
            return x_new, (x, tn, eps)

        rows = net.table(ns.astype(jnp.float32))
        x, (xs, ts, preds) = jax.lax.scan(step, x, (ns, jax.random.split(kz, T), rows),
                                          unroll=unroll)
        return jnp.clip(x, -1.0, 1.0), Trajectory(xs[points], ts[points], preds[points])

    def sample(f: PredictFn, s: jax.Array, key: jax.Array, shape: tuple[int, ...]):
        return run(plain_chain(f, s), key, shape)

    def noise(a0, n, eps):
        n = jnp.asarray(n, jnp.int32)
        sa, sb = sqrt_ab[n], sqrt_1mab[n]
        return sa[..., None] * a0 + sb[..., None] * eps

    def invert(x, n, eps):
        n = jnp.asarray(n, jnp.int32)
        sa, sb = sqrt_ab[n], sqrt_1mab[n]
        return jnp.clip((x - sb[..., None] * eps) / sa[..., None], -1.0, 1.0)

    return Generative(
        sample=sample,
        noise=noise,
        target=lambda a0, eps: eps,
        draw_time=lambda key, shape: jax.random.randint(key, shape, 0, T),
        invert=invert,
        run=run,
    )
