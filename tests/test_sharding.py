"""Seeds sharded over devices and processes give the same results as on one device (forced host
devices, jax.distributed over CPU processes)."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
from conftest import TINY_RUN

from esac_mjx import checkpoint


def _returns(run_dir):
    rows = [json.loads(line) for line in open(os.path.join(run_dir, "metrics.jsonl"))]
    return sorted((r["epoch"], r["seed"], r["eval_return_mean"], r["critic_loss"]) for r in rows)


def test_two_processes_equal_one(tiny_run, tmp_path):
    """jax.distributed over 2 CPU processes x 2 devices: the CLI's 4-seed run (its metrics rows
    and every seed's checkpointed parameters) matches the same run in one process on one device
    (tiny_run); only process 0 writes the log."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "esac_mjx.cli", *TINY_RUN, "--quiet", "--no-render",
           "--logdir", str(tmp_path / "multi"), "--coordinator", f"127.0.0.1:{port}",
           "--num-processes", "2"]
    env2 = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    # XLA's gloo collectives wait at most 30 s for the other process: on a busy 2-core machine one
    # process can be that late, so nothing else of this test runs beside the pair.
    procs = [subprocess.Popen([*cmd, "--process-id", str(i)], env=env2, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    outs = [p.communicate(timeout=900) for p in procs]
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, (out[-2000:], err[-3000:])
    assert os.listdir(tmp_path / "multi" / "checkpoints")
    a, b = _returns(tmp_path / "multi"), _returns(tiny_run)
    assert len(a) == 2 * 4 and [x[:2] for x in a] == [x[:2] for x in b]
    for x, y in zip(a, b):
        assert (abs(x[2] - y[2]) <= 1e-4 * max(1.0, abs(y[2]))
                and abs(x[3] - y[3]) <= 1e-4 * max(1.0, abs(y[3]))), (x, y)
    multi_params, single_params = (
        checkpoint.load_params(str(d / "checkpoints"), seed_index=None)[2]
        for d in (tmp_path / "multi", tiny_run))
    for x, y in zip(jax.tree_util.tree_leaves(multi_params),
                    jax.tree_util.tree_leaves(single_params), strict=True):
        assert x.shape[0] == 4  # every seed's parameters, each process's shard among them
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)


SHARDED_EPOCH = """
import json, sys
import jax, numpy as np
sys.path.insert(0, {tests!r})
from conftest import TINY, TINY_SIZES
from esac_mjx import envs, presets
from esac_mjx.train import make_train, seed_keys
tr = make_train(presets.get("quick", **TINY, fused_sampling=True), envs.make_env("point_mass_jax"),
                **TINY_SIZES)
out = {{}}
for name, devices in (("sharded", jax.devices()), ("one", jax.devices()[:1])):
    ts = tr.init(seed_keys(0, 2), devices=devices)
    for length in (6, 6):
        ts, m = tr.epoch(ts, length)
    out[name] = dict(
        loss=np.asarray(m["critic_loss"]).tolist(),
        first_bad=np.asarray(m["first_nonfinite_iter"]).tolist(),
        params=[np.asarray(x).tolist() for x in jax.tree_util.tree_leaves(ts.seeds.agent.policy)],
        devices=len(ts.seeds.key.sharding.device_set), programs=tr.program(ts)._cache_size())
    if name == "sharded":
        out["hlo"] = tr.program(ts).lower(ts, 6).compile().as_text()
print("RESULT", json.dumps(out))
"""


def test_sharded_epoch_runs_each_devices_seeds_alone():
    """Two forced host devices, the fused-kernel config (Pallas interpreter): the seed-sharded
    epoch (shard_map) matches the one-device epoch, compiles once for two epochs, and its program
    holds no collective, so each device computes only its own seeds."""
    import re

    code = SHARDED_EPOCH.format(tests=os.path.dirname(__file__))
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    p = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.split("RESULT ", 1)[1])
    sharded, one = out["sharded"], out["one"]
    assert (sharded["devices"], one["devices"]) == (2, 1)
    assert sharded["programs"] == 1, "epoch 2 must reuse epoch 1's sharded program"
    assert sharded["first_bad"] == one["first_bad"] == [6, 6]  # per seed: no iteration went bad
    np.testing.assert_allclose(sharded["loss"], one["loss"], rtol=1e-5)
    for x, y in zip(sharded["params"], one["params"], strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    collectives = r"\b(all-gather|all-reduce|collective-permute|all-to-all|reduce-scatter)\b"
    assert re.findall(collectives, out["hlo"]) == []


def _mosaic_blocks(text: str) -> list[int]:
    """Each Mosaic launch's leading operand dimension (heads x the seeds it computes)."""
    import re
    return [int(m) for m in re.findall(r"custom_call @mosaic_gpu\w*\(.*? : \(tensor<(\d+)x", text)]


def test_sharded_epoch_lowers_for_two_hoppers_with_each_kernel_on_its_own_seeds(monkeypatch):
    """The Mosaic-kernel config lowered for CUDA on an abstract mesh of 2 H100s: the sharded epoch
    holds the one-device epoch's kernel launches, each over one device's seed only (half the
    one-device launch's blocks), and no collective."""
    import re

    from conftest import TINY, TINY_SIZES, abstract_state

    from esac_mjx import envs, presets
    from esac_mjx.train import TrainState, make_train

    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")  # the kernel, not the interpreter
    cfg = presets.get("quick", **{**TINY, "hidden": (64, 64)}, fused_sampling=True,
                      fused_kernel="mosaic", precision="bf16")
    tr = make_train(cfg, envs.make_env("point_mass_jax"), **TINY_SIZES)
    ts = abstract_state(tr, 2)
    h100 = jax.sharding.AbstractDevice(device_kind="NVIDIA H100 80GB HBM3", num_cores=132,
                                       platform="gpu")
    P = jax.sharding.PartitionSpec

    def lowered(n: int) -> str:
        mesh = jax.sharding.AbstractMesh((n,), ("seeds",), abstract_device=h100)
        shape = lambda a, spec: jax.ShapeDtypeStruct(  # noqa: E731
            a.shape, a.dtype, sharding=jax.sharding.NamedSharding(mesh, spec))
        st = TrainState(jax.tree.map(lambda a: shape(a, P("seeds")), ts.seeds),
                        shape(ts.env_steps, P()), shape(ts.grad_steps, P()))
        with jax.sharding.use_abstract_mesh(mesh):
            return tr.program(st).trace(st, 6).lower(lowering_platforms=("cuda",)).as_text()

    one, two = lowered(1), lowered(2)
    blocks_one, blocks_two = _mosaic_blocks(one), _mosaic_blocks(two)
    assert blocks_one and len(blocks_two) == len(blocks_one)
    assert blocks_two == [b // 2 for b in blocks_one], (blocks_one, blocks_two)
    collectives = r"\b(all_gather|all_reduce|collective_permute|all_to_all|reduce_scatter)\b"
    assert re.findall(collectives, two) == []
