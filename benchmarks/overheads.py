"""Per-iteration overheads beside their baselines, in one process: the auto-reset and the seed vmap.

python -m benchmarks.overheads --env ant --out overheads.jsonl
Rows (ms per call, median of steady-state calls, and the ratio to the row's baseline):
- env step at num_envs: the raw vectorised step; `envs.step` with `skip_idle_reset` (the reset
  drawn only on steps that end an episode); `envs.step` as the trainer runs it (drawn every step);
  `envs.step` restarting from a pool of 1024 reset states (the trainer's `reset_pool_size`).
- one SAC update (critic, policy, alpha) at batch 256: a plain call, and under a size-1 vmap (as
  a one-seed run traces it)."""
from __future__ import annotations

import argparse
import sys
import time

import jax

from benchmarks.profile import random_batch
from benchmarks.rows import emit_row
from esac_mjx import envs, presets
from esac_mjx.agent import Agent
from esac_mjx.provenance import device_name
from experiments.cli_args import add_flags


def interleaved(fns: dict[str, tuple], rounds: int = 15, reps: int = 3) -> dict[str, float]:
    """Median ms per call of each fn(*args), the variants timed in turn within each round, so a
    slow patch of a shared machine hits them all alike (sequential medians swung 0.7-1.3x here)."""
    for f, args in fns.values():
        jax.block_until_ready(f(*args))
    ts: dict[str, list[float]] = {n: [] for n in fns}
    for _ in range(rounds):
        for n, (f, args) in fns.items():
            t0 = time.perf_counter()
            for _ in range(reps):
                jax.block_until_ready(f(*args))
            ts[n].append((time.perf_counter() - t0) / reps)
    return {n: 1e3 * sorted(v)[len(v) // 2] for n, v in ts.items()}


def env_rows(env, num_envs: int, iters: int) -> dict[str, float]:
    _, d = envs.env_dims(env)
    variants = {
        "raw_step": lambda c, a, k: (c._replace(state=jax.vmap(env.step)(c.state, a)), None),
        # (carry, transition): the transition is an output, as the trainer's replay insert needs it
        "skip_idle_reset": lambda c, a, k: envs.step(env, c, a, k, 1000, skip_idle_reset=True)[:2],
        "always_reset": lambda c, a, k: envs.step(env, c, a, k, 1000)[:2],
        "reset_pool": lambda c, a, k: envs.step(env, c, a, k, 1000, pool=pool)[:2],
    }
    c0 = jax.jit(lambda k: envs.reset(env, k, num_envs))(jax.random.PRNGKey(0))
    pool = jax.jit(lambda k: envs.reset_pool(env, k, 1024))(jax.random.PRNGKey(3))
    fns = {}
    for name, f in variants.items():
        def run(c, key, f=f):
            def body(c, k):
                return f(c, jax.random.uniform(k, (num_envs, d), minval=-1, maxval=1), k)
            return jax.lax.scan(body, c, jax.random.split(key, iters))
        fns[name] = (jax.jit(run), (c0, jax.random.PRNGKey(1)))
    return {n: ms / iters for n, ms in interleaved(fns).items()}


def update_rows(obs_dim: int, d: int, batch_size: int) -> dict[str, float]:
    ag = Agent(presets.get("sac", batch_size=batch_size), obs_dim, d, 10**6)
    key = jax.random.PRNGKey(0)
    st = ag.init(key)
    b = random_batch(key, batch_size, obs_dim, d)

    def update(st, b, k):
        k1, k2, k3 = jax.random.split(k, 3)
        st, _ = ag.critic_step(st, b, k1)
        st, _ = ag.policy_step(st, b, k2)
        return ag.alpha_step(st, b, k3)[0]

    one = lambda t: jax.tree_util.tree_map(lambda x: x[None], t)
    return interleaved({"plain": (jax.jit(update), (st, b, key)),
                        "vmap_1": (jax.jit(jax.vmap(update, in_axes=(0, 0, None))),
                                   (one(st), one(b), key))},
                       rounds=30, reps=5)


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    add_flags(p, env="ant", num_envs=5, batch_size=256, out="overheads.jsonl")
    p.add_argument("--iters", type=int, default=200, help="env steps per timed call")
    a = p.parse_args(argv)
    env = envs.make_env(a.env)
    base = {"env": a.env, "device": device_name(),
            "date": time.strftime("%Y-%m-%d")}
    e = env_rows(env, a.num_envs, a.iters)
    for name in ("skip_idle_reset", "always_reset", "reset_pool"):
        emit_row(a.out, {**base, "part": "env_step", "variant": name, "num_envs": a.num_envs,
                         "ms": e[name], "raw_step_ms": e["raw_step"],
                         "vs_raw_step": e[name] / e["raw_step"]})
    u = update_rows(*envs.env_dims(env), a.batch_size)
    emit_row(a.out, {**base, "part": "sac_update", "variant": "vmap_1", "batch_size": a.batch_size,
                     "ms": u["vmap_1"], "plain_ms": u["plain"],
                     "vs_plain": u["vmap_1"] / u["plain"]})
    return 0


if __name__ == "__main__":
    sys.exit(main())
