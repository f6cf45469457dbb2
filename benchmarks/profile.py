"""Break one training iteration into its parts: time, counted MLP FLOPs and utilisation of the
matmul ceilings measured in the same process.

python -m benchmarks.profile --env ant --precision tf32,bf16 --out profile.jsonl

`--preset sac`: env step, act, critic / policy / alpha steps, buffer (the Gaussian actor's parts).

Parts (one seed, or --seeds N vmapped as training runs them; the paper protocol unless
overridden): env step, acting chains alone, the whole act step for best_of_n and for TIDE (their
difference is TIDE's extra passes), the critic step (with its a' chains), the policy loss's
candidate sampling alone, the whole policy step (sampling, critic weights, loss
forward/backward, Adam, Polyak), replay insert + sample. FLOPs count only the MLP matmuls
(2 * fan_in * fan_out per row per layer; backward counted as 2x forward)."""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from benchmarks.counts import (
    byte_counts,
    chain_step_ops,
    flop_counts,
    hoist_table,
    sac_flop_counts,
    step_flops,
)
from benchmarks.rows import emit_row, error_row, run_concurrently
from esac_mjx import envs, presets, replay
from esac_mjx.agent import Agent, Batch
from esac_mjx.backbones import sample_heads
from esac_mjx.config import FUSED_KERNELS, FUSED_PRECISIONS, ESACConfig
from esac_mjx.provenance import device_name
from experiments.cli_args import add_flags

# Parts the fused kernel does not touch: not re-timed in the fused variant.
FUSED_SKIP = ("env_step", "buffer_insert_sample")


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


def seeded(parts_: dict[str, tuple[Callable, tuple, float]], n: int
           ) -> dict[str, tuple[Callable, tuple, float]]:
    """The parts as n seeds run them in one program (training vmaps every seed's state): each
    fn vmapped over a leading seed axis of n copies of its args (timings do not depend on the
    values), its counted FLOPs n times one seed's."""
    if n == 1:
        return parts_
    copies = lambda args: jax.tree_util.tree_map(  # noqa: E731
        lambda x: jnp.broadcast_to(x, (n, *jnp.shape(x))), args)
    return {k: (jax.jit(jax.vmap(fn)), copies(args), n * flops)
            for k, (fn, args, flops) in parts_.items()}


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
    p.add_argument("--seeds", type=int, default=1,
                   help="seeds in one program: each part vmapped over them, as training runs them")
    p.add_argument("--flops-only", action="store_true",
                   help="print counted FLOPs and the env-steps/s they allow at --at TFLOP/s; run "
                        "nothing")
    p.add_argument("--updates-per-step", type=int, default=1, help="with --flops-only")
    p.add_argument("--at", default="325,615", help="TFLOP/s for --flops-only's bounds")
    p.add_argument("--hoist-table", action="store_true",
                   help="print counted FLOPs and bytes of the sampling parts with and without "
                   "hoist_first_layer at each --precision; run nothing")
    a = p.parse_args(argv)
    if a.seeds < 1:
        p.error(f"--seeds {a.seeds}: give an integer >= 1")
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
        nbytes[(prec, kernel)] = {k: a.seeds * b
                                  for k, b in byte_counts(cfg, obs_dim, d, a.num_envs).items()}
        for name, part in seeded(parts(cfg, env, a.num_envs), a.seeds).items():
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
              "num_seeds": a.seeds, "part": name, **row})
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
