"""Policy and critic MLPs, and the stacked (leading head axis) init/apply used for every
ensemble."""
from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from esac_mjx.activations import activation, net_activation
from esac_mjx.config import ESACConfig

Params = Any


def dense(features: int, precision: str = "tf32") -> nn.Dense:
    """A Dense layer whose matmul runs at `precision` (config.PRECISIONS); params stay f32 (so
    switching precision changes no parameter tree and no checkpoint) and the output is f32 (bf16
    casts only the operands, accumulating in f32), except bf16_act's bf16 output."""
    if precision == "bf16_act":  # bf16 result too: the MLP keeps its hidden activations in bf16
        return nn.Dense(features, dtype=jnp.bfloat16)
    if precision == "bf16":
        return nn.Dense(features, dtype=jnp.bfloat16,
                        dot_general=functools.partial(jax.lax.dot_general,
                                                      preferred_element_type=jnp.float32))
    if precision == "float32":
        return nn.Dense(features, precision=jax.lax.Precision.HIGHEST)
    if precision == "tf32":
        return nn.Dense(features)
    raise ValueError(f"precision={precision!r} is not allowed; choose float32, tf32, bf16 or "
                     "bf16_act")


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    act: str = "mish"
    precision: str = "tf32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        f = activation(self.act)
        keep = jnp.bfloat16 if self.precision == "bf16_act" else jnp.float32
        for h in self.hidden:
            x = f(dense(h, self.precision)(x).astype(keep))
        # an f32 output either way
        last = "bf16" if self.precision == "bf16_act" else self.precision
        return dense(self.out, last)(x).astype(jnp.float32)


def sinusoidal(t: jax.Array, dim: int) -> jax.Array:
    """Transformer-style embedding of a (float) time of shape (...) -> (..., dim)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(10000.0) * jnp.arange(half) / max(half - 1, 1))
    ang = t[..., None] * freqs
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)


class PolicyNet(nn.Module):
    """f(x, time, s) -> R^d: noise (diffusion) or velocity (flow) prediction."""
    hidden: Sequence[int]
    action_dim: int
    act: str = "mish"
    temb_dim: int = 16
    time_scale: float = 1.0
    precision: str = "tf32"
    fused: bool = False  # policy_forward runs the MLP through kernels.fused_mlp (no gradient)
    kernel: str = "triton"  # which fused kernel: "mosaic*" = kernels_mosaic.mosaic_mlp
    hoist: bool = False  # policy_forward and the chains split the first layer (`split_policy`)
    chain: bool = False  # with a mosaic kernel: flow chains run whole (`policy_flow_chain`)
    warpgroups: int = 0  # the mosaic kernels' warpgroups a program; 0: picked for each launch
    temb_act: str = "mish"  # the time embedding's (net_activation of "mish")

    @nn.compact
    def __call__(self, x: jax.Array, time: jax.Array, s: jax.Array) -> jax.Array:
        e = sinusoidal(jnp.asarray(time, x.dtype) * self.time_scale, self.temb_dim)
        e = nn.Dense(self.temb_dim)(activation(self.temb_act)(nn.Dense(2 * self.temb_dim)(e)))
        e = jnp.broadcast_to(e, x.shape[:-1] + e.shape[-1:])
        return MLP(self.hidden, self.action_dim, self.act, self.precision)(
            jnp.concatenate([s, x, e], axis=-1))


def _dense_apply(p: Params, x: jax.Array) -> jax.Array:
    return x @ p["kernel"] + p["bias"]


def policy_forward(net: PolicyNet, params: Params, x: jax.Array, time: jax.Array,
                   s: jax.Array) -> jax.Array:
    """net.apply(params, x, time, s) with `time` and `s` broadcast against x's leading axes: with
    `net.hoist` through `split_policy` (their first-layer parts at their own shapes), with
    `net.fused` through the fused Pallas kernel (forward only: for chains under stop_gradient),
    else the plain MLP on every row (a scalar time is embedded once, as PolicyNet does)."""
    if net.hoist and not net.fused:
        sp = split_policy(net, params)
        return sp.rest(x, sp.state(s), sp.time(time))
    s = jnp.broadcast_to(s, x.shape[:-1] + s.shape[-1:])
    if jnp.ndim(time):
        time = jnp.broadcast_to(time, x.shape[:-1])
    if isinstance(net, WithPrior):  # the same two nets `WithPrior.apply` adds, fused or not
        prior = {"params": jax.lax.stop_gradient(params[PRIOR_KEY])}
        return (policy_forward(net.net, {"params": params["params"]}, x, time, s)
                + net.scale * policy_forward(net.net, prior, x, time, s))
    if not net.fused:
        return net.apply(params, x, time, s)
    from esac_mjx import kernels

    p = params["params"]
    e = _time_embedding(net, p, time, x.dtype)
    e = jnp.broadcast_to(e, x.shape[:-1] + e.shape[-1:])
    ks, bs = kernels.mlp_layers(p["MLP_0"])
    rows = jnp.concatenate([s, x, e], axis=-1)
    if net.kernel.startswith("mosaic"):
        from esac_mjx import kernels_mosaic
        return kernels_mosaic.mosaic_mlp(rows, ks, bs, approx_math=net.kernel == "mosaic_approx",
                                         warpgroups=net.warpgroups or None)
    cd = jnp.bfloat16 if net.precision == "bf16" else jnp.float32
    return kernels.fused_mlp(rows, ks, bs, compute_dtype=cd)


def policy_flow_chain(net: PolicyNet, params: Params, s: jax.Array, x0: jax.Array,
                      times: jax.Array, points: tuple[int, ...]
                      ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The Euler chain x <- x - net(x, times[i], s) / T from x0, all T steps in one
    `kernels_chain` launch (net.fused with a mosaic kernel): the final x and x, v at the steps
    `points` (increasing), as kernels_chain.mosaic_flow_chain returns them."""
    from esac_mjx import kernels, kernels_chain

    p = params["params"]
    ks, bs = kernels.mlp_layers(p["MLP_0"])
    return kernels_chain.mosaic_flow_chain(
        s, x0, _time_embedding(net, p, times, x0.dtype), ks, bs, points=points,
        approx_math=net.kernel == "mosaic_approx", warpgroups=net.warpgroups or None)


def _time_embedding(net: PolicyNet, p: Params, time: jax.Array, dtype) -> jax.Array:
    """PolicyNet's time-embedding MLP from its raw params (..., ) -> (..., temb). Flax named the
    inner Dense(2 * temb) "Dense_1" because the outer Dense(temb) was constructed first."""
    e = sinusoidal(jnp.asarray(time, dtype) * net.time_scale, net.temb_dim)
    return _dense_apply(p["Dense_0"], activation(net.temb_act)(_dense_apply(p["Dense_1"], e)))


# ------------------------------------------------------------------------ the hoisted first layer
def _matmul(x: jax.Array, kernel: jax.Array, precision: str) -> jax.Array:
    """x @ kernel as `dense(_, precision)` multiplies, but always with an f32 result (bf16_act's
    rounding to bf16 is `_add_bias`'s, after the parts are summed)."""
    if precision.startswith("bf16"):
        return jax.lax.dot_general(x.astype(jnp.bfloat16), kernel.astype(jnp.bfloat16),
                                   (((x.ndim - 1,), (0,)), ((), ())),
                                   preferred_element_type=jnp.float32)
    hi = jax.lax.Precision.HIGHEST if precision == "float32" else None
    return jnp.matmul(x, kernel, precision=hi)


def _add_bias(y: jax.Array, bias: jax.Array, precision: str) -> jax.Array:
    """`dense(_, precision)`'s bias add on its matmul result y (f32): the bias rounded to bf16
    under bf16; bf16_act rounds y to bf16 first and adds in bf16, as its Dense does."""
    if precision == "bf16_act":
        return y.astype(jnp.bfloat16) + bias.astype(jnp.bfloat16)
    if precision == "bf16":
        return y + bias.astype(jnp.bfloat16)
    return y + bias


class SplitPolicy(NamedTuple):
    """A policy net with its first layer cut by input: W [s; x; e(t)] + b =
    W_s s + W_e e(t) + W_x x + b. `state(s)` and `time(t)` give their parts at their own shapes
    (a chain of T steps holds s fixed, and its T times are shared by the batch: so W_s s once per
    chain and a (T, hidden) table of W_e e(t), not both on every row at every step);
    `rest(x, state_part, time_part)` adds W_x x and the bias and runs the remaining layers, with
    the parts broadcast against x's rows. The same function as the plain net up to the order of
    the first layer's f32 sum (and so, for bf16_act, a rare flip of its bf16 rounding)."""
    state: Callable[[jax.Array], Any]
    time: Callable[[jax.Array], Any]
    rest: Callable[[jax.Array, Any, Any], jax.Array]


def split_policy(net: PolicyNet | WithPrior, params: Params) -> SplitPolicy:
    """`net`'s SplitPolicy at `params` (one head's); WithPrior splits both of its nets."""
    if isinstance(net, WithPrior):
        main = split_policy(net.net, {"params": params["params"]})
        prior = split_policy(net.net, {"params": jax.lax.stop_gradient(params[PRIOR_KEY])})
        return SplitPolicy(lambda s: (main.state(s), prior.state(s)),
                           lambda t: (main.time(t), prior.time(t)),
                           lambda x, hs, ht: (main.rest(x, hs[0], ht[0])
                                              + net.scale * prior.rest(x, hs[1], ht[1])))
    p, prec = params["params"], net.precision
    layers = [p["MLP_0"][f"Dense_{i}"] for i in range(len(net.hidden) + 1)]
    w0 = layers[0]["kernel"]  # rows: [s; x; e], as PolicyNet concatenates

    def state(s: jax.Array) -> jax.Array:
        return _matmul(s, w0[:s.shape[-1]], prec)

    def time(t: jax.Array) -> jax.Array:
        return _matmul(_time_embedding(net, p, t, jnp.float32), w0[-net.temb_dim:], prec)

    def rest(x: jax.Array, hs: jax.Array, ht: jax.Array) -> jax.Array:
        d = x.shape[-1]
        obs = w0.shape[0] - d - net.temb_dim
        f, keep = activation(net.act), jnp.bfloat16 if prec == "bf16_act" else jnp.float32
        h = f(_add_bias(_matmul(x, w0[obs:obs + d], prec) + hs + ht, layers[0]["bias"], prec)
              .astype(keep))
        for width, lp in zip(net.hidden[1:], layers[1:-1]):  # as MLP.__call__ from layer 1 on
            h = f(dense(width, prec).apply({"params": lp}, h).astype(keep))
        last = "bf16" if prec == "bf16_act" else prec
        return dense(net.action_dim, last).apply({"params": layers[-1]}, h).astype(jnp.float32)

    return SplitPolicy(state, time, rest)


class CriticNet(nn.Module):
    hidden: Sequence[int]
    act: str = "mish"
    precision: str = "tf32"
    fused: bool = False  # critic_forward runs the MLP through kernels_mosaic (no gradient)
    kernel: str = "mosaic"  # "mosaic" or "mosaic_approx"
    warpgroups: int = 0  # warpgroups a program; 0: picked for each launch

    @nn.compact
    def __call__(self, s: jax.Array, a: jax.Array) -> jax.Array:
        return MLP(self.hidden, 1, self.act, self.precision)(
            jnp.concatenate([s, a], axis=-1))[..., 0]


def critic_forward(net: CriticNet, params: Params, s: jax.Array, a: jax.Array) -> jax.Array:
    """net.apply(params, s, a); with `net.fused` through the Mosaic MLP kernel, forward only: for
    reads whose result no gradient flows through (the kernel has no VJP)."""
    if not net.fused:
        return net.apply(params, s, a)
    from esac_mjx import kernels, kernels_mosaic

    ks, bs = kernels.mlp_layers(params["params"]["MLP_0"])
    rows = jnp.concatenate([s, a], axis=-1)
    q = kernels_mosaic.mosaic_mlp(rows, ks, bs, approx_math=net.kernel == "mosaic_approx",
                                  warpgroups=net.warpgroups or None)
    return q[..., 0]


class GaussianActor(nn.Module):
    """SAC actor: mean and clipped log-std of a pre-tanh Gaussian."""
    hidden: Sequence[int]
    action_dim: int
    act: str = "relu"
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    precision: str = "tf32"

    @nn.compact
    def __call__(self, s: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.action_dim, self.act, self.precision)(s)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


def make_policy_net(cfg: ESACConfig, action_dim: int) -> nn.Module | WithPrior:
    if cfg.backbone == "gaussian":
        return GaussianActor(cfg.hidden, action_dim, net_activation(cfg), cfg.log_std_min,
                             cfg.log_std_max, cfg.precision)
    scale = cfg.flow_time_scale if cfg.backbone == "flow" else 1.0
    net = PolicyNet(cfg.hidden, action_dim, net_activation(cfg), cfg.time_embed_dim, scale,
                    cfg.precision, cfg.fused_sampling, cfg.fused_kernel, cfg.hoist_first_layer,
                    cfg.fused_chain, cfg.kernel_warpgroups, net_activation(cfg, "mish"))
    return WithPrior(net, cfg.prior_scale) if cfg.prior_scale > 0 else net


def make_critic_net(cfg: ESACConfig) -> CriticNet:
    return CriticNet(cfg.critic_hidden, net_activation(cfg), cfg.precision, cfg.fused_critic,
                     cfg.fused_kernel, cfg.kernel_warpgroups)


def init_stacked(module: nn.Module, key: jax.Array, num: int, *example: jax.Array) -> Params:
    """`num` independently initialised parameter trees stacked on a leading axis."""
    return jax.vmap(lambda k: module.init(k, *example))(jax.random.split(key, num))


def apply_stacked(module: nn.Module, params: Params, *inputs: jax.Array,
                  in_axes: tuple[int | None, ...] | None = None) -> jax.Array:
    """Apply every stacked member in one vmapped call. in_axes per input: 0 = one slice per member,
    None = the same input for all members (default: all shared)."""
    axes = in_axes if in_axes is not None else (None,) * len(inputs)
    return jax.vmap(module.apply, in_axes=(0, *axes))(params, *inputs)


def param_count(params: Params) -> int:
    return sum(int(x.size) for x in jax.tree_util.tree_leaves(params))


# ----------------------------------------------------------------------------- Theorem 1's variants
PRIOR_KEY = "prior"  # where WithPrior keeps the fixed prior's weights, beside "params"


def trained_params(policy: Params) -> Params:
    """The heads' trained weights: without a randomized prior's fixed ones (prior_scale > 0),
    which differ between heads by construction and never move."""
    if isinstance(policy, dict) and PRIOR_KEY in policy:
        return {k: v for k, v in policy.items() if k != PRIOR_KEY}
    return policy


class WithPrior:
    """Randomized prior functions (Osband et al. 2018): `net`'s output plus `scale` times the
    output of a fixed copy of `net` with its own initialisation. The prior's weights sit beside the
    trained ones, {"params": trained, "prior": prior}, so they are stacked per head, checkpointed
    and vmapped like them; `apply` reads them through stop_gradient, so their gradient is exactly
    zero and Adam leaves them unchanged. Other attributes (action_dim, fused, ...) are `net`'s."""

    def __init__(self, net: nn.Module, scale: float):
        self.net, self.scale = net, float(scale)

    def init(self, key: jax.Array, *example: jax.Array) -> Params:
        k_net, k_prior = jax.random.split(key)
        return {"params": self.net.init(k_net, *example)["params"],
                PRIOR_KEY: self.net.init(k_prior, *example)["params"]}

    def apply(self, variables: Params, *inputs: jax.Array) -> jax.Array:
        prior = jax.lax.stop_gradient(variables[PRIOR_KEY])
        return (self.net.apply({"params": variables["params"]}, *inputs)
                + self.scale * self.net.apply({"params": prior}, *inputs))

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name == "net":
            raise AttributeError(name)
        return getattr(self.net, name)

    def __repr__(self) -> str:
        return f"WithPrior({self.net!r}, scale={self.scale})"


def torso_mask(params: Params, num_hidden: int) -> Params:
    """True on the torso leaves of a policy tree (cfg.policy_sharing): every trained layer but the
    MLP's last hidden layer and its output layer, i.e. the time embedding and hidden layers
    0 .. num_hidden - 2; False on those two head layers and on a prior's (untrained) leaves."""
    def is_torso(path: tuple, _leaf: Any) -> bool:
        keys = [getattr(k, "key", None) for k in path]
        if not keys or keys[0] != "params":
            return False
        if "MLP_0" in keys:
            layer = keys[keys.index("MLP_0") + 1]
            return int(str(layer).split("_")[-1]) < num_hidden - 1
        return True

    return jax.tree_util.tree_map_with_path(is_torso, params)


def tie_heads(params: Params, mask: Params) -> Params:
    """Stacked params with head 0's copy of every masked (torso) leaf in every head."""
    return jax.tree_util.tree_map(lambda x, m: jnp.broadcast_to(x[:1], x.shape) if m else x,
                                  params, mask)


def tied_torso(tx: optax.GradientTransformation,
               is_torso: Callable[[Params], Params]) -> optax.GradientTransformation:
    """`tx` on stacked params whose torso copies are one tied parameter: each torso leaf's
    gradient is replaced by its sum over the head axis (the gradient of the shared-parameter
    model), broadcast back to every head. Copies that start equal (`tie_heads`) then get equal
    updates under any elementwise `tx` (Adam), and stay bit-identical through Polyak averaging."""
    def update(grads: Params, state: Any, params: Params | None = None):
        mask = is_torso(grads)
        tie = lambda g, m: jnp.broadcast_to(g.sum(0, keepdims=True), g.shape) if m else g
        tied = jax.tree_util.tree_map(tie, grads, mask)
        return tx.update(tied, state, params)

    return optax.GradientTransformation(tx.init, update)


def policy_optimizer(cfg: ESACConfig,
                     tx: optax.GradientTransformation) -> optax.GradientTransformation:
    """The policy's optimiser: `tx`, with the torso tied across heads under
    policy_sharing="backbone"."""
    if cfg.policy_sharing != "backbone":
        return tx
    return tied_torso(tx, lambda p: torso_mask(p, len(cfg.hidden)))


def tie_policy_init(cfg: ESACConfig, params: Params) -> Params:
    """Freshly initialised stacked policy params as cfg.policy_sharing wants them: unchanged, or
    ("backbone") with head 0's torso in every head."""
    if cfg.policy_sharing != "backbone":
        return params
    return tie_heads(params, torso_mask(params, len(cfg.hidden)))
