"""DDPM backbone: the network predicts noise; ancestral sampling with x0 clipped at each step."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from esac_mjx.backbones import Generative, PredictFn, Trajectory, tide_indices
from esac_mjx.config import ESACConfig


def schedule(cfg: ESACConfig) -> tuple[jax.Array, jax.Array]:
    """betas and alpha_bar, indexed by the 0-based step n."""
    betas = cfg.beta_scale * jnp.linspace(cfg.beta_min, cfg.beta_max, cfg.denoise_steps)
    return betas, jnp.cumprod(1.0 - betas)


def make(cfg: ESACConfig) -> Generative:
    T = cfg.denoise_steps
    betas, abar = schedule(cfg)
    abar_prev = jnp.concatenate([jnp.ones(1), abar[:-1]])
    # Posterior q(x_{n} | x_{n+1}, x0) of the 0-based chain; variance 0 at the last call (n = 0).
    coef_x0 = betas * jnp.sqrt(abar_prev) / (1.0 - abar)
    coef_xt = (1.0 - abar_prev) * jnp.sqrt(1.0 - betas) / (1.0 - abar)
    post_std = jnp.sqrt(betas * (1.0 - abar_prev) / (1.0 - abar))
    points = tide_indices(cfg)

    def predict_x0(x, n, eps):
        return jnp.clip((x - jnp.sqrt(1.0 - abar[n]) * eps) / jnp.sqrt(abar[n]), -1.0, 1.0)

    def sample(f: PredictFn, s: jax.Array, key: jax.Array, shape: tuple[int, ...]):
        k0, kz = jax.random.split(key)
        x = 0.5 * jax.random.normal(k0, shape)

        def step(x, inp):
            n, k = inp
            tn = n.astype(x.dtype)
            eps = f(x, tn, s)
            mean = coef_x0[n] * predict_x0(x, n, eps) + coef_xt[n] * x
            x_new = mean + post_std[n] * jax.random.normal(k, shape)
            return x_new, (x, tn, eps)

        ns = jnp.arange(T - 1, -1, -1)
        x, (xs, ts, preds) = jax.lax.scan(step, x, (ns, jax.random.split(kz, T)))
        return jnp.clip(x, -1.0, 1.0), Trajectory(xs[points], ts[points], preds[points])

    def noise(a0, n, eps):
        n = jnp.asarray(n, jnp.int32)
        sa, sb = jnp.sqrt(abar[n]), jnp.sqrt(1.0 - abar[n])
        return sa[..., None] * a0 + sb[..., None] * eps

    def invert(x, n, eps):
        n = jnp.asarray(n, jnp.int32)
        sa, sb = jnp.sqrt(abar[n]), jnp.sqrt(1.0 - abar[n])
        return jnp.clip((x - sb[..., None] * eps) / sa[..., None], -1.0, 1.0)

    return Generative(
        sample=sample,
        noise=noise,
        target=lambda a0, eps: eps,
        draw_time=lambda key, shape: jax.random.randint(key, shape, 0, T),
        invert=invert,
    )
