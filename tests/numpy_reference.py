"""numpy float64 references and small set-ups shared by the math tests (test_math, test_chains)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from esac_mjx import networks
from esac_mjx.config import ESACConfig

RTOL = 1e-5
ATOL = 1e-6
# DDPM chains: the schedule is built in float64, so float32 chain arithmetic alone is left.
DDPM_RTOL = 2e-5


# ----------------------------------------------------------------------------- helpers
def rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(seed)


def f32(x) -> jax.Array:
    return jnp.asarray(np.asarray(x), jnp.float32)


def np64(x) -> np.ndarray:
    return np.asarray(x, np.float64)


def np_mish(x: np.ndarray) -> np.ndarray:
    return x * np.tanh(np.logaddexp(0.0, x))


def np_mlp(x, kernels, biases, operand=np64) -> np.ndarray:
    """float64 Mish MLP; `operand` maps each matmul operand (x, every kernel and every hidden
    activation a layer reads) first, e.g. to round it as a kernel's compute dtype does."""
    h = operand(x)
    for i, (k, b) in enumerate(zip(kernels, biases)):
        h = h @ operand(k) + np64(b)
        if i < len(kernels) - 1:
            h = operand(np_mish(h))
    return h


def np_critic(params, i: int, s: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Critic i of a stacked CriticNet tree, in float64: Mish MLP on concat(s, a), scalar output."""
    layers = params["params"]["MLP_0"]
    names = sorted(layers, key=lambda n: int(n.split("_")[1]))
    h = np.concatenate([np64(s), np64(a)], axis=-1)
    for j, name in enumerate(names):
        h = h @ np64(layers[name]["kernel"][i]) + np64(layers[name]["bias"][i])
        if j < len(names) - 1:
            h = np_mish(h)
    return h[..., 0]


def np_softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def np_ddpm_schedule(T: int) -> tuple[np.ndarray, np.ndarray]:
    betas = 0.8 * np.linspace(1e-4, 0.999, T)
    return betas, np.cumprod(1.0 - betas)


def tide_ns(T: int) -> list[int]:
    return sorted({0, T // 4, T // 2, (3 * T) // 4})


def rel_diff(a, b) -> float:
    a, b = np64(a), np64(b)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(a), 1e-30))


def tree_rel_diff(t1, t2) -> float:
    flat = lambda t: np.concatenate([np64(x).ravel() for x in jax.tree_util.tree_leaves(t)])
    return rel_diff(flat(t1), flat(t2))


_init_stacked_jit = jax.jit(networks.init_stacked, static_argnums=(0, 2))


def init_stacked(module, seed: int, num: int, *example):
    """networks.init_stacked, compiled once per (module, num, shapes): eager init is slow on CPU."""
    return _init_stacked_jit(module, jax.random.PRNGKey(seed), num, *example)


def critic_setup(num: int, obs_dim: int, action_dim: int, hidden=(16, 16), seed: int = 0):
    net = networks.make_critic_net(ESACConfig(critic_hidden=hidden))
    params = init_stacked(net, seed, num, jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim)))
    return net, params
