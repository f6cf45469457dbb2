"""Conditional flow matching: x_t = (1 - t) a0 + t eps, velocity eps - a0, Euler from t = 1 to 0."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from esac_mjx.backbones.base import (
    ChainNet,
    Generative,
    PredictFn,
    Trajectory,
    plain_chain,
    tide_indices,
)
from esac_mjx.config import ESACConfig
from esac_mjx.networks import policy_flow_chain

# (x_t - t eps) / (1 - t) blows up at t = 1; candidates from "reverse" draw t below this.
T_MAX_INVERT = 0.999


def make(cfg: ESACConfig) -> Generative:
    T = cfg.denoise_steps
    points = tide_indices(cfg)
    unroll = cfg.chain_scan_unroll

    times = (jnp.arange(T - 1, -1, -1) + 1).astype(jnp.float32) / T  # t of the calls, in order

    def run(net: ChainNet, key: jax.Array, shape: tuple[int, ...]):
        x = jax.random.normal(key, shape)

        def step(x, inp):
            t, row = inp
            v = net.predict(x, t, row)
            return x - v / T, (x, t, v)

        x, (xs, ts, preds) = jax.lax.scan(step, x, (times, net.table(times)), unroll=unroll)
        return jnp.clip(x, -1.0, 1.0), Trajectory(xs[points], ts[points], preds[points])

    def sample(f: PredictFn, s: jax.Array, key: jax.Array, shape: tuple[int, ...]):
        return run(plain_chain(f, s), key, shape)

    def noise(a0, t, eps):
        t = jnp.asarray(t)[..., None]
        return (1.0 - t) * a0 + t * eps

    def invert(x, t, eps):
        t = jnp.asarray(t)[..., None]
        return jnp.clip((x - t * eps) / (1.0 - t), -1.0, 1.0)

    # the TIDE points in call order, and the kernel's increasing order of them
    calls = points.tolist()
    order = tuple(sorted(set(calls)))
    back = jnp.asarray([order.index(c) for c in calls])

    def run_fused(net, params, s, key, shape):
        xT, xs, vs = policy_flow_chain(net, params, s, jax.random.normal(key, shape), times,
                                       order)
        return jnp.clip(xT, -1.0, 1.0), Trajectory(xs[back], times[points], vs[back])

    return Generative(
        sample=sample,
        noise=noise,
        target=lambda a0, eps: eps - a0,
        # U(0, T_MAX_INVERT]: U(0, 1] less its last 0.1%, so both candidate modes can invert.
        draw_time=lambda key, shape: T_MAX_INVERT * (1.0 - jax.random.uniform(key, shape)),
        invert=invert,
        run=run,
        run_fused=run_fused,
    )
