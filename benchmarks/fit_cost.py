"""The policy loss's differentiated fit alone (`losses.fit_error`, its forward and backward
w.r.t. every head's parameters) at a config's sizes: XLA's own count of the compiled program's
bytes accessed and FLOPs, and with `--time` its time on this device, for each variant of the
fields that change how it is computed (precision, mish_grad). The count needs no
GPU: on a CPU it reads the CPU program's fusions, a proxy for the GPU's."""
from __future__ import annotations

import argparse
import sys
import time

import jax
import jax.numpy as jnp

from benchmarks.profile import timeit
from benchmarks.rows import emit_row, error_row
from esac_mjx import losses, presets
from esac_mjx.config import ESACConfig
from esac_mjx.networks import init_stacked, make_policy_net
from esac_mjx.provenance import device_name

ANT = (27, 8)  # obs and action dims
VARIANTS = {  # name -> the fields it sets over the preset's
    "bf16": {"precision": "bf16"},
    "bf16_mish_cf": {"precision": "bf16", "mish_grad": "closed_form"},
    "bf16_act": {"precision": "bf16_act"},
    "bf16_act_mish_cf": {"precision": "bf16_act", "mish_grad": "closed_form"},
    "tf32": {"precision": "tf32"},
    "tf32_mish_cf": {"precision": "tf32", "mish_grad": "closed_form"},
}


def fit_program(cfg: ESACConfig, obs_dim: int, d: int, seeds: int = 1):
    """(jitted grad of the fit's weighted loss, its arguments) at cfg's sizes: K heads, batch B,
    num_mc candidates a state, `seeds` seeds vmapped as training does."""
    K, B, M = cfg.num_heads, cfg.batch_size, cfg.num_mc
    net = make_policy_net(cfg, d)
    key = jax.random.PRNGKey(0)
    ks = jax.random.split(key, 6)
    init = lambda k: init_stacked(net, k, K, jnp.zeros((1, d)), jnp.zeros((1,)),  # noqa: E731
                                  jnp.zeros((1, obs_dim)))
    params = jax.vmap(init)(jax.random.split(ks[0], seeds))
    x = jax.random.normal(ks[1], (seeds, K, B, M, d))
    t = jax.random.uniform(ks[2], (seeds, K, B))
    s = jax.random.normal(ks[3], (seeds, B, obs_dim))
    target = jax.random.normal(ks[4], (seeds, K, B, M, d))
    w = jax.nn.softmax(jax.random.normal(ks[5], (seeds, K, B, M)), axis=-1)

    def loss(p, x, t, s, target, w):
        return jnp.sum(w * losses.fit_error(net, p, x, t, s, target)) / (K * B)

    grad = jax.jit(jax.vmap(jax.grad(loss)))
    return grad, (params, x, t, s, target, w)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="esac_flow",  # a generative one: SAC has no fit
                   choices=[n for n in presets.names() if presets.get(n).backbone != "gaussian"])
    p.add_argument("--variants", default=",".join(VARIANTS),
                   help=f"comma-separated, of {list(VARIANTS)}")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--batch-size", type=int, default=0, help="0: the preset's")
    p.add_argument("--time", action="store_true", help="also time each program on this device")
    p.add_argument("--out", default="fit_cost.jsonl")
    a = p.parse_args(argv)
    names = a.variants.split(",")
    bad = [n for n in names if n not in VARIANTS]
    if bad or a.seeds < 1 or a.batch_size < 0:
        what = (f"--variants {bad[0]!r}: choose from {list(VARIANTS)}" if bad else
                f"--seeds {a.seeds} / --batch-size {a.batch_size}: seeds >= 1, batch size >= 0")
        print(what, file=sys.stderr)
        return 2
    base = presets.get(a.preset, **({"batch_size": a.batch_size} if a.batch_size else {}))
    device, date = device_name(), time.strftime("%Y-%m-%d")
    for name in names:
        cfg = base.replace(**VARIANTS[name]).validate()
        row = {"device": device, "date": date, "part": "fit", "variant": name,
               "preset": a.preset, "seeds": a.seeds, "rows_per_seed":
               cfg.num_heads * cfg.batch_size * cfg.num_mc, **VARIANTS[name]}
        try:
            grad, args = fit_program(cfg, *ANT, a.seeds)
            compiled = grad.lower(*args).compile()
            cost = compiled.cost_analysis()
            cost = cost[0] if isinstance(cost, list) else cost
            row |= {"bytes_accessed_gb": cost["bytes accessed"] / 1e9,
                    "gflops": cost["flops"] / 1e9}
            if a.time:
                row["ms"] = 1e3 * timeit(compiled, *args, reps=5)
        except Exception as e:  # a variant this device cannot run says why; the rest go on
            row |= error_row(e)
        emit_row(a.out, row)
    return 0


if __name__ == "__main__":
    sys.exit(main())
