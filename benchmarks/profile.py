"""Break one training iteration into its parts: time, counted MLP FLOPs and utilisation of the
matmul ceilings measured in the same process.

python -m benchmarks.profile --env ant --precision tf32,bf16 --out profile.jsonl

`--preset sac`: env step, act, critic / policy / alpha steps, buffer (the Gaussian actor's parts).

Parts (one seed, the paper protocol unless overridden): env step, acting chains alone, the whole
act step for best_of_n and for TIDE (their difference is TIDE's extra passes), the critic step
(with its a' chains), the policy loss's candidate sampling alone, the whole policy step (sampling,
critic weights, loss forward/backward, Adam, Polyak), replay insert + sample. FLOPs count only the
MLP matmuls (2 * fan_in * fan_out per row per layer; backward counted as 2x forward)."""
from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks.rows import emit_row, error_row, run_concurrently
from esac_mjx import envs, presets, replay
from esac_mjx.agent import Agent, Batch
from esac_mjx.backbones import sample_heads
from esac_mjx.config import FUSED_KERNELS, FUSED_PRECISIONS, ESACConfig
from esac_mjx.provenance import device_name
from experiments.cli_args import add_flags

# Parts the fused kernel does not touch: not re-timed in the fused variant.
FUSED_SKIP = ("env_step", "buffer_insert_sample")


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


def bandwidth_ceiling(n_bytes: int = 1 << 30) -> float:
    """GB/s of one elementwise pass (read + write) over an f32 array of n_bytes."""
    x = jnp.ones((n_bytes // 4,), jnp.float32)
    return 2 * n_bytes / timeit(jax.jit(lambda v: v * 2.0), x, reps=10) / 1e9


def timeit(fn: Callable, *args: Any, reps: int = 20) -> float:
    """Median seconds of a steady-state call (compiled once before timing)."""
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return sorted(ts)[len(ts) // 2]


def matmul_ceilings(n: int = 8192) -> dict[str, float]:
    """TFLOP/s of one n x n x n matmul at each precision (f32 accumulation for bf16)."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    a, b = jax.random.normal(k1, (n, n)), jax.random.normal(k2, (n, n))
    runs = {
        "float32": jax.jit(lambda x, y: jnp.dot(x, y, precision=jax.lax.Precision.HIGHEST)),
        "tf32": jax.jit(jnp.dot),
        "bf16": jax.jit(lambda x, y: jax.lax.dot(x.astype(jnp.bfloat16), y.astype(jnp.bfloat16),
                                                 preferred_element_type=jnp.float32)),
    }
    return {k: 2 * n**3 / timeit(f, a, b, reps=10) / 1e12 for k, f in runs.items()}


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
    op = 2 if cfg.precision.startswith("bf16") else 4
    act = 2 if cfg.precision == "bf16_act" else 4
    per = functools.partial(mlp_bytes, op_bytes=op, act_bytes=act)
    fan = obs_dim + d + cfg.time_embed_dim
    rows.append({"part": "one row-step", "flop_plain": mlp_flops(fan, cfg.hidden, d),
                 "flop_hoisted": mlp_flops(d, cfg.hidden, d), "byte_plain": per(fan, cfg.hidden, d),
                 "byte_hoisted": per(d, cfg.hidden, d),
                 # the plain path also writes its concat(s, x, e) operand (not in mlp_bytes)
                 "concat_byte_plain": fan * op})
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
    op = 2 if cfg.precision.startswith("bf16") else 4
    act = 2 if cfg.precision == "bf16_act" else 4
    return flop_counts(cfg, obs_dim, d, num_envs,
                       functools.partial(mlp_bytes, op_bytes=op, act_bytes=act))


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


def random_batch(key: jax.Array, B: int, obs_dim: int, d: int) -> Batch:
    """A replay minibatch of random values (timings do not depend on them; no episode ends)."""
    ks = jax.random.split(key, 4)
    return Batch(jax.random.normal(ks[0], (B, obs_dim)),
                 jax.random.uniform(ks[1], (B, d), minval=-1), jax.random.normal(ks[2], (B,)),
                 jax.random.normal(ks[3], (B, obs_dim)), jnp.zeros(B))


def _common_parts(env, ag: Agent, st, obs_dim: int, d: int, E: int, B: int, key: jax.Array) -> dict:
    carry = envs.reset(env, key, E)
    obs = carry.state.obs
    rb = replay.create(100_000, obs_dim, d)
    a_rand = jax.random.uniform(key, (E, d), minval=-1)

    def buffer(rb, k):
        rb = replay.insert(rb, obs, a_rand, jnp.zeros(E), obs, jnp.zeros(E), jnp.zeros(E))
        return rb, replay.sample(rb, k, B)

    batch = random_batch(key, B, obs_dim, d)
    return {
        "env_step": (jax.jit(lambda c, a, k: envs.step(env, c, a, k, 1000)[0]),
                     (carry, a_rand, key)),
        "critic_step": (jax.jit(ag.critic_step), (st, batch, key)),
        "policy_step": (jax.jit(ag.policy_step), (st, batch, key)),
        "buffer_insert_sample": (jax.jit(buffer), (rb, key)),
    }, obs, batch


def sac_parts(cfg: ESACConfig, env, num_envs: int) -> dict[str, tuple[Callable, tuple, float]]:
    """The Gaussian (SAC) preset's parts: env step, act, critic / policy / alpha steps, buffer."""
    obs_dim, d = envs.env_dims(env)
    key = jax.random.PRNGKey(0)
    ag = Agent(cfg, obs_dim, d, 10**6)
    st, ex = ag.init(key), ag.init_explore(key, num_envs)
    fns, obs, batch = _common_parts(env, ag, st, obs_dim, d, num_envs, cfg.batch_size, key)
    fns |= {"act": (jax.jit(ag.act), (st, ex, obs, key)),
            "alpha_step": (jax.jit(ag.alpha_step), (st, batch, key))}
    flops = sac_flop_counts(cfg, obs_dim, d, num_envs)
    return {k: (fn, args, flops[k]) for k, (fn, args) in fns.items()}


def parts(cfg: ESACConfig, env, num_envs: int) -> dict[str, tuple[Callable, tuple, float]]:
    """name -> (jitted fn, args, counted MLP FLOPs of one call)."""
    if cfg.backbone == "gaussian":
        return sac_parts(cfg, env, num_envs)
    obs_dim, d = envs.env_dims(env)
    E, N, B, M = num_envs, cfg.num_particles, cfg.batch_size, cfg.num_mc
    flops = flop_counts(cfg, obs_dim, d, num_envs)
    key = jax.random.PRNGKey(0)
    agents = {x: Agent(cfg.replace(exploration=x), obs_dim, d, 10**6)
              for x in ("best_of_n", "tide")}
    ag = agents["tide"]
    st = ag.init(key)
    ex = ag.init_explore(key, E)
    common, obs, batch = _common_parts(env, ag, st, obs_dim, d, E, B, key)

    # One state row per env / sample, broadcast over its draws, as the actor and the loss call it.
    def chains(st, obs, k):
        return sample_heads(ag.gen, ag.policy_net, st.policy_target, obs[:, None], k, (E, N, d))[0]

    def cand_sampling(st, s, k):
        return sample_heads(ag.gen, ag.policy_net, st.policy, s[:, None], k, (B, M, d))[0]

    fns = {
        "env_step": common["env_step"],
        "act_chains": (jax.jit(chains), (st, obs, key)),
        "act_best_of_n": (jax.jit(agents["best_of_n"].act), (st, ex, obs, key)),
        "act_tide": (jax.jit(ag.act), (st, ex, obs, key)),
        "critic_step": common["critic_step"],
        "candidate_sampling": (jax.jit(cand_sampling), (st, batch.obs, key)),
        "policy_step": common["policy_step"],
        "buffer_insert_sample": common["buffer_insert_sample"],
    }
    return {k: (fn, args, flops[k]) for k, (fn, args) in fns.items()}


Variant = tuple[str, str | None, bool, bool]  # precision, fused kernel, fused_critic, fused_chain


def profile_variants(precisions: list[str], kernels: list[str], backbone: str,
                     fused_critic: bool = False, fused_chain: bool = False) -> list[Variant]:
    """(precision, fused kernel, fused_critic, fused_chain) to time: the plain path (None) at
    every precision, then each kernel at each precision it runs (the Mosaic ones at bf16 only;
    none for a Gaussian actor, which has no sampling chains), then with `fused_critic` each
    Mosaic one again with the critic reads fused too, then with `fused_chain` (flow only) each
    Mosaic variant so far again with whole-chain launches."""
    out: list[Variant] = [(p, None, False, False) for p in precisions]
    if backbone != "gaussian":
        out += [(p, k, False, False) for p in precisions if p in FUSED_PRECISIONS
                for k in kernels if p == "bf16" or not k.startswith("mosaic")]
    mosaic = lambda: [v for v in out if (v[1] or "").startswith("mosaic")]
    if fused_critic:
        out += [(p, k, True, False) for p, k, _, _ in mosaic()]
    if fused_chain and backbone == "flow":
        out += [(p, k, c, True) for p, k, c, _ in mosaic()]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    add_flags(p, env="ant", preset="esac_flow", num_envs=5, out="profile.jsonl", compile_workers=4)
    p.add_argument("--precision", default="tf32", help="comma list of config.PRECISIONS")
    p.add_argument("--fused", action=argparse.BooleanOptionalAction, default=True,
                   help="also time the sampling parts with fused_sampling (tf32/bf16 only)")
    p.add_argument("--fused-kernel", default="triton",
                   help="comma list of config.FUSED_KERNELS the fused parts run (the mosaic "
                        "ones at bf16 only)")
    p.add_argument("--fused-critic", action="store_true",
                   help="each Mosaic variant again with fused_critic (the no-gradient critic "
                        "reads through the kernel too)")
    p.add_argument("--fused-chain", action="store_true",
                   help="each Mosaic variant (with --fused-critic, those too) again with "
                        "fused_chain (each sampling chain in one launch; flow backbone)")
    p.add_argument("--flops-only", action="store_true",
                   help="print counted FLOPs and the env-steps/s they allow at --at TFLOP/s; run "
                        "nothing")
    p.add_argument("--updates-per-step", type=int, default=1, help="with --flops-only")
    p.add_argument("--at", default="325,615", help="TFLOP/s for --flops-only's bounds")
    p.add_argument("--hoist-table", action="store_true",
                   help="print counted FLOPs and bytes of the sampling parts with and without "
                   "hoist_first_layer at each --precision; run nothing")
    a = p.parse_args(argv)
    kernels_named = [k for k in a.fused_kernel.split(",") if k]
    if bad := [k for k in kernels_named if k not in FUSED_KERNELS]:
        p.error(f"--fused-kernel {','.join(bad)}: allowed {', '.join(FUSED_KERNELS)}")
    env = envs.make_env(a.env)
    if a.flops_only:
        return print_bounds(env, a)
    if a.hoist_table:
        obs_dim, d = envs.env_dims(env)
        for prec in a.precision.split(","):
            cfg = presets.get(a.preset, precision=prec)
            for row in hoist_table(cfg, obs_dim, d, a.num_envs):
                print(json.dumps({"precision": prec, "num_envs": a.num_envs, **row}))
            for hoist in (False, True):
                ops = chain_step_ops(cfg.replace(hoist_first_layer=hoist), obs_dim, d)
                print(json.dumps({"precision": prec, "hoist_first_layer": hoist,
                                  "part": "acting chain step ops", **ops}))
        return 0
    device = device_name()
    ceil = matmul_ceilings(8192 if jax.default_backend() != "cpu" else 1024)

    def emit(row: dict[str, Any]) -> None:
        row = {"env": a.env, "device": device, "date": time.strftime("%Y-%m-%d"), **row}
        emit_row(a.out, row)

    bw = bandwidth_ceiling(1 << 30 if jax.default_backend() != "cpu" else 1 << 26)
    emit({"part": "matmul_ceiling_tflops", **ceil})
    emit({"part": "bandwidth_ceiling_gb_per_s", "gb_per_s": bw})
    variants = profile_variants(a.precision.split(","), kernels_named if a.fused else [],
                                presets.get(a.preset).backbone, a.fused_critic, a.fused_chain)
    todo = {}
    obs_dim, d = envs.env_dims(env)
    nbytes = {}
    for prec, kernel, critic, chain in variants:
        cfg = presets.get(a.preset, precision=prec, fused_sampling=kernel is not None,
                          fused_kernel=kernel or "triton", fused_critic=critic,
                          fused_chain=chain)
        nbytes[(prec, kernel)] = byte_counts(cfg, obs_dim, d, a.num_envs)
        for name, part in parts(cfg, env, a.num_envs).items():
            if not (kernel and name in FUSED_SKIP):
                todo[(prec, kernel, critic, chain, name)] = part
    # Every part compiles at once, and only then is anything timed (rows.run_concurrently).
    compiled = run_concurrently({k: (lambda fn=fn, args=args: fn.lower(*args).compile())
                                 for k, (fn, args, _) in todo.items()}, a.compile_workers)
    for (prec, kernel, critic, chain, name), (fn, args, flops) in todo.items():
        failed = compiled[(prec, kernel, critic, chain, name)]
        if isinstance(failed, Exception):
            row = error_row(failed)
        else:
            try:
                dt = timeit(fn, *args)
                row = {"ms": 1e3 * dt, "tflop": flops / 1e12, "tflops_per_s": flops / dt / 1e12}
                ref = ceil["bf16" if prec.startswith("bf16") else prec]
                row["util_of_ceiling"] = row["tflops_per_s"] / ref if flops else None
                # not fused: the kernel keeps activations on chip
                if (b := nbytes[(prec, kernel)][name]) and not kernel:
                    row |= {"gbyte_unfused": b / 1e9, "util_of_bandwidth": b / dt / 1e9 / bw}
            except Exception as e:  # keep measuring the other parts; the row says what broke
                row = error_row(e)
        emit({"preset": a.preset, "precision": prec, "fused_sampling": kernel is not None,
              **({"fused_kernel": kernel} if kernel else {}),
              **({"fused_critic": True} if critic else {}),
              **({"fused_chain": True} if chain else {}), "num_envs": a.num_envs,
              "part": name, **row})
    return 0


def print_bounds(env, a: argparse.Namespace) -> int:
    """Counted FLOPs per part, per vectorised training step, and the env-steps/s upper bound at each
    --at rate (FLOPs alone: memory traffic and launches only lower it)."""
    obs_dim, d = envs.env_dims(env)
    cfg = presets.get(a.preset)
    row = {"env": a.env, "preset": a.preset, "num_envs": a.num_envs,
           "updates_per_step": a.updates_per_step,
           **{f"gflop_{k}": v / 1e9
              for k, v in flop_counts(cfg, obs_dim, d, a.num_envs).items() if v}}
    per_step = step_flops(cfg, obs_dim, d, a.num_envs, a.updates_per_step)
    row["tflop_per_vector_step"] = per_step / 1e12
    row["gflop_per_env_step"] = per_step / a.num_envs / 1e9
    for r in a.at.split(","):
        row[f"max_env_steps_per_s_at_{r}_tflops"] = a.num_envs * float(r) * 1e12 / per_step
    print(json.dumps(row, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
