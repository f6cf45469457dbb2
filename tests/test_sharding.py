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
