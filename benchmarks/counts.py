"""Counted work of one training iteration's parts: MLP FLOPs (2 fan_in fan_out per row per
layer, backward as 2x forward) and unfused HBM bytes, computed from a config alone (no device).
benchmarks.profile times the same parts against these counts."""
from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from esac_mjx.agent import Agent
from esac_mjx.backbones import sample_heads
from esac_mjx.config import ESACConfig


def mlp_flops(fan_in: int, hidden: tuple[int, ...], out: int) -> int:
    dims = (fan_in, *hidden, out)
    return 2 * sum(a * b for a, b in zip(dims[:-1], dims[1:]))


def mlp_bytes(fan_in: int, hidden: tuple[int, ...], out: int, op_bytes: int = 4,
              act_bytes: int = 4) -> int:
    """HBM bytes of one row through the MLP with nothing fused: each layer reads its operand
    (op_bytes a value: 2 in bf16) and writes its result (act_bytes: 4, or 2 for bf16_act's hidden
    layers; the last layer's is f32); each activation reads that result and writes the next
    operand. Weights are left out (read once per call, not per row)."""
    dims = (fan_in, *hidden, out)
    layers = sum(a * op_bytes for a in dims[:-1]) + sum(h * act_bytes for h in hidden) + out * 4
    return layers + sum(h * (act_bytes + op_bytes) for h in hidden)


def sac_flop_counts(cfg: ESACConfig, obs_dim: int, d: int, num_envs: int,
                    cost: Callable[..., int] = mlp_flops) -> dict[str, float]:
    """The Gaussian (SAC) parts: the actor outputs mean and log-std (2d); gradients are taken
    w.r.t. the actor's and critics' parameters (2x forward) or, in the actor loss, through the
    critics to the action only (1x forward). `cost`: per-row work of one MLP (mlp_flops, or
    mlp_bytes for the traffic count)."""
    C, E, B = cfg.num_critics, num_envs, cfg.batch_size
    f_a = cost(obs_dim, cfg.hidden, 2 * d)
    f_q = cost(obs_dim + d, cfg.critic_hidden, 1)
    return {"env_step": 0.0, "act": E * f_a, "critic_step": B * f_a + 4 * C * B * f_q,
            "policy_step": 3 * B * f_a + 2 * C * B * f_q, "alpha_step": B * f_a,
            "buffer_insert_sample": 0.0}


def chain_cost(cfg: ESACConfig, obs_dim: int, d: int, rows: int, states: int,
               cost: Callable[..., int] = mlp_flops, times: int = 0) -> float:
    """Counted cost of one head's policy calls over a T-step chain: `rows` rows a step, drawn at
    `states` distinct states. With cfg.hoist_first_layer the first layer is split
    (networks.split_policy): each row-step runs W_x x and the rest (an MLP with fan-in d), W_s s
    runs once per state and W_e e(t) once per time (a (T, hidden) table). `times` > 0: a
    single pass (TIDE's cross-head) of `rows` rows at that many distinct times, not a chain."""
    T = cfg.denoise_steps
    n_steps, n_times = (1, times) if times else (T, T)
    if not (cfg.hoist_first_layer and not cfg.fused_sampling):
        return rows * n_steps * cost(obs_dim + d + cfg.time_embed_dim, cfg.hidden, d)
    h1 = cfg.hidden[0]
    return (rows * n_steps * cost(d, cfg.hidden, d) + states * cost(obs_dim, (), h1)
            + n_times * cost(cfg.time_embed_dim, (), h1))


def flop_counts(cfg: ESACConfig, obs_dim: int, d: int, num_envs: int,
                cost: Callable[..., int] = mlp_flops) -> dict[str, float]:
    """Counted MLP FLOPs of one call of each part (the time-embedding MLP left out: 2 x 16 wide);
    with cost=mlp_bytes, the same rows' unfused HBM traffic (backward again 2x forward). The
    sampling chains and TIDE's passes follow cfg.hoist_first_layer (chain_cost); the policy
    loss's differentiated pass is always the plain MLP."""
    if cfg.backbone == "gaussian":
        return sac_flop_counts(cfg, obs_dim, d, num_envs, cost)
    K, C, E, N, B, M = (cfg.num_heads, cfg.num_critics, num_envs, cfg.num_particles,
                        cfg.batch_size, cfg.num_mc)
    P = len(cfg.tide_points)
    f_pol = cost(obs_dim + d + cfg.time_embed_dim, cfg.hidden, d)
    f_q = cost(obs_dim + d, cfg.critic_hidden, 1)
    chain = functools.partial(chain_cost, cfg, obs_dim, d, cost=cost)
    chain_f = K * chain(E * N, E)
    cand_f = K * chain(B * M, B)
    return {
        "env_step": 0.0,
        "act_chains": chain_f,
        "act_best_of_n": chain_f + 2 * K * E * N * f_q,
        "act_tide": chain_f + K * chain((K - 1) * P * E * N, E, times=P) + C * K * E * N * f_q,
        "critic_step": chain(B * N, B) + 2 * B * N * f_q + C * B * f_q + 3 * C * B * f_q,
        "candidate_sampling": cand_f,
        "policy_step": cand_f + 2 * K * B * M * f_q + 3 * K * B * M * f_pol,
        "buffer_insert_sample": 0.0,
    }


def hoist_table(cfg: ESACConfig, obs_dim: int, d: int, num_envs: int) -> list[dict[str, Any]]:
    """Counted FLOPs and unfused bytes of each sampling part and of one row-step, with and
    without hoist_first_layer, at cfg.precision (the prediction for the hoist, before timing)."""
    rows = []
    for part in ("act_chains", "act_tide", "critic_step", "candidate_sampling", "policy_step"):
        row: dict[str, Any] = {"part": part}
        for hoist in (False, True):
            c = cfg.replace(hoist_first_layer=hoist)
            tag = "hoisted" if hoist else "plain"
            row[f"gflop_{tag}"] = flop_counts(c, obs_dim, d, num_envs)[part] / 1e9
            row[f"gbyte_{tag}"] = byte_counts(c, obs_dim, d, num_envs)[part] / 1e9
        row["flop_ratio"] = row["gflop_hoisted"] / row["gflop_plain"]
        row["byte_ratio"] = row["gbyte_hoisted"] / row["gbyte_plain"]
        rows.append(row)
    per = _row_bytes(cfg)
    fan = obs_dim + d + cfg.time_embed_dim
    rows.append({"part": "one row-step", "flop_plain": mlp_flops(fan, cfg.hidden, d),
                 "flop_hoisted": mlp_flops(d, cfg.hidden, d), "byte_plain": per(fan, cfg.hidden, d),
                 "byte_hoisted": per(d, cfg.hidden, d),
                 # the plain path also writes its concat(s, x, e) operand (not in mlp_bytes)
                 "concat_byte_plain": fan * per.keywords["op_bytes"]})
    return rows


def chain_step_ops(cfg: ESACConfig, obs_dim: int, d: int, rows: int = 4) -> dict[str, int]:
    """Primitive ops in one step of the acting chain's loop body (all heads, traced at `rows`
    draws of one state: the op count does not depend on sizes): the matmuls and all ops, a
    proxy for the kernels a latency-bound step launches (XLA fuses the elementwise ones)."""
    ag = Agent(cfg, obs_dim, d, 10)
    st = jax.eval_shape(ag.init, jax.random.PRNGKey(0))
    s = jnp.zeros((1, 1, obs_dim))
    fn = lambda p, k: sample_heads(ag.gen, ag.policy_net, p, s, k, (1, rows, d))[0]
    jaxpr = jax.make_jaxpr(fn)(st.policy_target, jax.random.PRNGKey(0)).jaxpr
    scans = [e for e in _eqns(jaxpr) if e.primitive.name == "scan"
             and e.params["length"] == cfg.denoise_steps]
    body = list(_eqns(scans[0].params["jaxpr"].jaxpr))
    return {"dots": sum(e.primitive.name == "dot_general" for e in body), "ops": len(body)}


def _eqns(jaxpr):
    """Every equation of a jaxpr and of the jaxprs inside it (vmap, pjit, scan bodies)."""
    for e in jaxpr.eqns:
        yield e
        for v in e.params.values():
            for sub in v if isinstance(v, (list, tuple)) else [v]:
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns") and e.primitive.name != "scan":
                    yield from _eqns(inner)


def byte_counts(cfg: ESACConfig, obs_dim: int, d: int, num_envs: int) -> dict[str, float]:
    """Counted unfused HBM bytes of one call of each part (flop_counts' rows, mlp_bytes a row)."""
    return flop_counts(cfg, obs_dim, d, num_envs, _row_bytes(cfg))


def _row_bytes(cfg: ESACConfig) -> functools.partial:
    """mlp_bytes at cfg.precision's operand (2 bytes in bf16) and activation (2 in bf16_act)
    widths."""
    return functools.partial(mlp_bytes, op_bytes=2 if cfg.precision.startswith("bf16") else 4,
                             act_bytes=2 if cfg.precision == "bf16_act" else 4)


def step_flops(cfg: ESACConfig, obs_dim: int, d: int, num_envs: int,
               updates_per_step: int) -> float:
    """Counted FLOPs of one vectorised env step of training: acting plus its share of updates
    (a policy step every policy_delay critic steps)."""
    f = flop_counts(cfg, obs_dim, d, num_envs)
    if cfg.backbone == "gaussian":
        return f["act"] + updates_per_step * (f["critic_step"] + f["policy_step"] / cfg.policy_delay
                                              + f["alpha_step"] / cfg.alpha_delay)
    act = f["act_tide"] if cfg.exploration == "tide" else f["act_best_of_n"]
    return act + updates_per_step * (f["critic_step"] + f["policy_step"] / cfg.policy_delay)
