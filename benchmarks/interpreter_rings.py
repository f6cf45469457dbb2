"""The whole-chain kernel's deeper weight rings with two warpgroups, in Pallas' GPU interpreter,
against a float64 chain whose MLP reads bf16-rounded operands: one case a process, each slots x
stagger pair. For a many-core host: the interpreter's barrier callbacks block its thread pool,
so with two warpgroups it stalls on a 2-core machine (the suite keeps these cases out) and
finishes in seconds on 16 cores. Prints one line a case and appends a row to `--out`."""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

from benchmarks.rows import emit_row

TOLERANCE = 2e-3
CASE = r'''
import sys
import jax, jax.numpy as jnp, numpy as np
from esac_mjx import kernels_chain as kc
slots, stagger = int(sys.argv[1]), sys.argv[2] == "1"
D_S, D_A, TEMB, H, T, ROWS, POINTS = 27, 8, 16, 64, 4, 128, (0, 2)
key = jax.random.PRNGKey(0)
dims = (D_S + D_A + TEMB, H, H, H, D_A)
ks = [jax.random.normal(jax.random.fold_in(key, i), (a, b)) / np.sqrt(a)
      for i, (a, b) in enumerate(zip(dims[:-1], dims[1:]))]
bs = [0.1 * jax.random.normal(jax.random.fold_in(key, 10 + i), (b,))
      for i, b in enumerate(dims[1:])]
s = jax.random.normal(jax.random.fold_in(key, 1), (ROWS, D_S))
x0 = jax.random.normal(jax.random.fold_in(key, 2), (ROWS, D_A))
e = jax.random.normal(jax.random.fold_in(key, 3), (T, TEMB))
bf = lambda a: np.asarray(jnp.asarray(a).astype(jnp.bfloat16).astype(jnp.float32), np.float64)
out = kc.mosaic_flow_chain(s, x0, e, ks, bs, points=POINTS, warpgroups=2, slots=slots,
                           stagger=stagger)
x = np.float64(x0); xs, vs = [], []
for i in range(T):
    h = np.concatenate([np.float64(s), x, np.broadcast_to(np.float64(e[i]), (ROWS, TEMB))], -1)
    for j, (k, b) in enumerate(zip(ks, bs)):
        h = bf(h) @ bf(k) + np.float64(b)
        if j < len(ks) - 1:
            h = h * np.tanh(np.log1p(np.exp(h)))
    if i in POINTS:
        xs.append(x.copy()); vs.append(h)
    x = x - h / T
want = (x, np.stack(xs), np.stack(vs))
print(max(float(np.abs(np.asarray(g, np.float64) - w).max()) for g, w in zip(out, want)))
'''


def run_case(slots: int, stagger: bool, timeout: float) -> dict:
    """One case in a fresh CPU process: its largest error, or why there is none."""
    t0 = time.time()
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    try:
        p = subprocess.run([sys.executable, "-c", CASE, str(slots), str(int(stagger))],
                           capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"no result in {timeout:g} s"}
    lines = p.stdout.split()
    if p.returncode or not lines:
        return {"error": p.stderr.strip()[-300:] or f"exit {p.returncode}"}
    err = float(lines[-1])
    return {"max_abs_err": err, "ok": err < TOLERANCE, "s": round(time.time() - t0, 1)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--slots", default="2,3,4", help="ring depths, comma-separated (each >= 2)")
    p.add_argument("--timeout", type=float, default=90.0, help="seconds a case may take")
    p.add_argument("--out", default="interpreter_rings.jsonl")
    a = p.parse_args(argv)
    try:
        slots = [int(v) for v in a.slots.split(",")]
    except ValueError:
        slots = []
    if not slots or min(slots) < 2:
        print(f"--slots {a.slots!r}: comma-separated ring depths, each >= 2", file=sys.stderr)
        return 2
    cores = os.cpu_count()
    for stagger in (False, True):
        for n in slots:
            emit_row(a.out, {"part": "interpreter_rings", "warpgroups": 2, "slots": n,
                             "stagger": stagger, "cpu_cores": cores,
                             **run_case(n, stagger, a.timeout)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
