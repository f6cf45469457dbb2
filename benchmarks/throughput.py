"""Training throughput of our presets beside raw MJX and Brax's own SAC, in one process.

python -m benchmarks.throughput --env ant --out results.jsonl
Each row: setting, method, env-steps/s and updates/s of a steady-state epoch (compile excluded)."""
from __future__ import annotations

import argparse
import functools
import sys
import time
from typing import Any, NamedTuple

import jax
import numpy as np

from benchmarks.rows import emit_row, error_row, run_concurrently
from esac_mjx import envs, presets
from esac_mjx.provenance import device_name
from esac_mjx.train import make_train, seed_keys
from experiments.cli_args import add_flags

SETTINGS = {
    # The paper protocol: 5 envs, one gradient step per vectorised env step, batch 256.
    "paper": {"num_envs": 5, "updates_per_step": 1, "batch_size": 256, "iters": 300},
    # Massively parallel: 1024 envs, one gradient step per 64 env steps.
    "parallel": {"num_envs": 1024, "updates_per_step": 16, "batch_size": 256, "iters": 20},
    # Performance target 5 (benchmarks/RESULTS.md): 4096 envs, one gradient step per 64 env steps.
    "massive": {"num_envs": 4096, "updates_per_step": 64, "batch_size": 256, "iters": 5},
}
FASTEST = {"precision": "bf16", "fused_sampling": True, "fused_kernel": "mosaic_approx",
           "fused_chain": True, "fused_critic": True}
STREAMS = {"lagged_updates": True, "update_stream": 1}
STATIC = {"static_schedule": True}
METHODS = {
    "sac": ("sac", {}),
    "sdac": ("sdac", {}),
    "esac_flow_tide": ("esac_flow", {}),
    "esac_flow_tide_plain": ("esac_flow", {"fast_path": "off"}),  # the plain XLA path
    "esac_flow_best_of_n": ("esac_flow", {"exploration": "best_of_n"}),
    "esac_flow_tide_bf16": ("esac_flow", {"precision": "bf16"}),
    "esac_flow_tide_bf16_act": ("esac_flow", {"precision": "bf16_act"}),
    "esac_flow_tide_float32": ("esac_flow", {"precision": "float32"}),
    "sac_bf16": ("sac", {"precision": "bf16"}),
    "esac_flow_tide_fused_bf16": ("esac_flow", {"precision": "bf16", "fused_sampling": True}),
    "esac_flow_tide_fused_tf32": ("esac_flow", {"fused_sampling": True}),
    "esac_flow_tide_unrolled": ("esac_flow", {"chain_unroll": 20}),
    # The fastest measured path (Hopper GPUs): bf16 Mosaic kernels, whole chains, fused reads.
    "esac_flow_tide_fastest": ("esac_flow", FASTEST),
    # The default restarts from each seed's fixed pool of reset states; these draw a fresh reset
    # every step.
    "sac_fresh_reset": ("sac", {"reset_pool_size": 0}),
    "esac_flow_tide_fresh_reset": ("esac_flow", {"reset_pool_size": 0}),
    "esac_flow_best_of_n_unrolled": ("esac_flow", {"exploration": "best_of_n", "chain_unroll": 20}),
    # Updates from the replay before the iteration's env step (lagged_updates), and those updates
    # on a second GPU stream beside the env step (the process needs XLA_FLAGS to hold
    # validation.STREAM_FLAG).
    "sac_lagged": ("sac", {"lagged_updates": True}),
    "sac_streams": ("sac", STREAMS),
    "esac_flow_tide_fastest_streams": ("esac_flow", {**FASTEST, **STREAMS}),
    # Epochs past warm-up with the update schedule fixed at compile time: no conditionals.
    "sac_static": ("sac", STATIC),
    "sac_streams_static": ("sac", {**STREAMS, **STATIC}),
    "esac_flow_tide_fastest_static": ("esac_flow", {**FASTEST, **STATIC}),
    "esac_flow_tide_fastest_streams_static": ("esac_flow", {**FASTEST, **STREAMS, **STATIC}),
    # Adam over one flat vector a network (optax.flatten): fewer, larger kernels an update.
    "sac_flat": ("sac", {"flat_optimizer": True}),
    "esac_flow_tide_fastest_flat": ("esac_flow", {**FASTEST, "flat_optimizer": True}),
}
DEFAULT_METHODS = "sac,sdac,esac_flow_tide,esac_flow_best_of_n"


def raw_env_rate(env, num_envs: int, iters: int) -> float:
    """MJX env steps/s of the vectorised step alone (random actions, no resets)."""
    _, act = envs.env_dims(env)

    @jax.jit
    def run(st, key):
        def body(st, k):
            a = jax.random.uniform(k, (num_envs, act), minval=-1, maxval=1)
            return jax.vmap(env.step)(st, a), None
        return jax.lax.scan(body, st, jax.random.split(key, iters))[0]

    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    jax.block_until_ready(run(st, jax.random.PRNGKey(1)))
    t0 = time.perf_counter()
    jax.block_until_ready(run(st, jax.random.PRNGKey(2)))
    return num_envs * iters / (time.perf_counter() - t0)


class Prepared(NamedTuple):
    trainer: Any
    state: Any
    iters: int
    compile_s: float


def prepare(env, preset: str, overrides: dict[str, Any], setting: dict[str, Any],
            num_seeds: int = 1) -> Prepared:
    """Build the trainer and its state and compile the epoch ahead of time (the jit's own cache
    then holds the executable, so the first timed call does not compile). Thread-safe: see
    prepare_all."""
    E, ups, iters = setting["num_envs"], setting["updates_per_step"], setting["iters"]
    cfg = presets.get(preset, batch_size=setting["batch_size"], updates_per_step=ups,
                      warmup_steps=E, buffer_size=max(100_000, 4 * E * iters), **overrides)
    tr = make_train(cfg, env, num_envs=E, episode_length=1000, num_timesteps=1_000_000,
                    num_eval_envs=1)
    ts = tr.init(seed_keys(0, num_seeds))
    t0 = time.perf_counter()
    tr.compile_epoch(ts, iters)
    return Prepared(tr, ts, iters, time.perf_counter() - t0)


def measure(p: Prepared) -> dict[str, float]:
    """Steady-state rates of the second epoch (the first covers the short warm-up)."""
    return measure_on(p)[0]


def measure_on(p: Prepared) -> tuple[dict[str, float], Prepared]:
    """measure(p), and p with the state its epochs returned (an epoch donates the state it is
    given, so measuring again needs the new one)."""
    tr, ts, iters = p.trainer, p.state, p.iters
    E, num_seeds = tr.num_envs, ts.seeds.key.shape[0]
    t0 = time.perf_counter()
    ts, m = tr.epoch(ts, iters)
    jax.block_until_ready(m)
    first = time.perf_counter() - t0
    g0 = int(ts.grad_steps)
    t0 = time.perf_counter()
    ts, m = tr.epoch(ts, iters)
    jax.block_until_ready(m)
    dt = time.perf_counter() - t0
    return {"env_steps_per_s": num_seeds * E * iters / dt,
            "updates_per_s": (int(ts.grad_steps) - g0) / dt,
            "iteration_ms": 1e3 * dt / iters, "compile_s": p.compile_s, "first_epoch_s": first,
            "finite": bool(np.isfinite(np.asarray(m["critic_loss"])).all())}, p._replace(state=ts)


def prepare_all(specs: dict[str, tuple], workers: int) -> dict[str, Any]:
    """name -> Prepared (or its error row) for each name -> prepare() arguments, all compiled at
    once (rows.run_concurrently)."""
    done = run_concurrently({k: functools.partial(prepare, *args) for k, args in specs.items()},
                            workers)
    return {k: error_row(v) if isinstance(v, Exception) else v for k, v in done.items()}


def measure_or_error(p: Any) -> dict[str, Any]:
    """measure() of a Prepared, or the error row it already is / that measuring raised."""
    if not isinstance(p, Prepared):
        return p
    try:
        return measure(p)
    except Exception as e:  # keep measuring the others; the row says what broke
        return error_row(e)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_flags(p, env="ant", out="throughput.jsonl", compile_workers=4)
    p.add_argument("--settings", default="paper,parallel")
    p.add_argument("--methods", default=DEFAULT_METHODS, help=f"comma list of {list(METHODS)}")
    p.add_argument("--brax", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--iters", type=int, default=None,
                   help="iterations per timed epoch (default: each setting's own); longer epochs "
                   "spread the per-epoch costs (the restart pool's rebuild) as training does")
    return p


def main(argv=None) -> int:
    p = parser()
    a = p.parse_args(argv)
    if a.iters is not None and a.iters < 1:
        p.error(f"--iters={a.iters} must be >= 1")
    env = envs.make_env(a.env)
    device = device_name()

    def emit(row: dict[str, Any]) -> None:
        row = {"env": a.env, "device": device, "date": time.strftime("%Y-%m-%d"), **row}
        emit_row(a.out, row)

    def emit_brax(name: str, s: dict[str, Any]) -> None:
        try:
            from benchmarks.brax_sac import run_brax_sac
            steps = 30_000 if name == "paper" else 300_000
            r = run_brax_sac(a.env, steps, s["num_envs"], s["batch_size"], s["updates_per_step"],
                             episode_length=1000, min_replay_size=min(2000, steps // 4),
                             max_replay_size=max(100_000, steps), num_evals=4)
        except Exception as e:
            r = error_row(e)
        emit({"setting": name, "method": "brax_sac",
              **{k: v for k, v in s.items() if k != "iters"}, **r})

    methods = a.methods.split(",")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        p.error(f"unknown method(s) {unknown}; known: {list(METHODS)}")
    for name in a.settings.split(","):
        s = {**SETTINGS[name], **({"iters": a.iters} if a.iters else {})}
        done = prepare_all({m: (env, *METHODS[m], s) for m in methods}, a.compile_workers)
        emit({"setting": name, "method": "raw_mjx", "num_envs": s["num_envs"],
              "env_steps_per_s": raw_env_rate(env, s["num_envs"], 200)})
        for m in methods:
            emit({"setting": name, "method": m, "compile_workers": a.compile_workers, **s,
                  **measure_or_error(done.pop(m))})
        if a.brax:
            emit_brax(name, s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
