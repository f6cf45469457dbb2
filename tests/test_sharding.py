"""Seeds sharded over devices and processes give the same results as on one device (forced host
devices, jax.distributed over CPU processes)."""
from __future__ import annotations

import os
import subprocess
import sys

import jax
import numpy as np

TINY = ["--env", "point_mass_jax", "--preset", "quick", "--num-timesteps", "96", "--num-envs", "2",
        "--episode-length", "12", "--num-seeds", "4", "--num-evals", "2", "--num-eval-envs", "2",
        "--warmup-steps", "16", "--batch-size", "8", "--buffer-size", "96", "--num-heads", "2",
        "--hidden", "16,16", "--critic-hidden", "16,16", "--denoise-steps", "4",
        "--num-particles", "4", "--num-mc", "4", "--eval-candidates", "4", "--tide-window", "16",
        "--quiet", "--no-render"]


def _returns(run_dir):
    import json
    rows = [json.loads(l) for l in open(os.path.join(run_dir, "metrics.jsonl"))]
    return [(r["epoch"], r["seed"], r["eval_return_mean"], r["critic_loss"]) for r in rows]


def test_two_processes_equal_one(tmp_path):
    """jax.distributed over 2 CPU processes x 2 devices: the CLI's 4-seed run (its metrics rows
    and every seed's checkpointed parameters) matches the same run in one process on one device;
    only process 0 writes the log."""
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "esac_mjx.cli", *TINY]
    env2 = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    procs = [subprocess.Popen([*cmd, "--logdir", str(tmp_path / "multi"), "--coordinator",
                               f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)],
                              env=env2, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    # The pair first, without the single-process run beside it: XLA's gloo collectives wait at most
    # 30 s for the other process, and on a busy 2-core machine one process can be that late (seen
    # under pytest -n 4 plus other load: "CoordinationServiceError ... duration: 29.99s"). This
    # takes one of the competing processes away; it does not make the test immune to heavy load.
    outs = [p.communicate(timeout=900) for p in procs]
    single = subprocess.run([*cmd, "--logdir", str(tmp_path / "single")], capture_output=True,
                            text=True, timeout=900)
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, (out[-2000:], err[-3000:])
    assert single.returncode == 0, single.stderr[-3000:]
    assert os.listdir(tmp_path / "multi" / "checkpoints")
    a, b = _returns(tmp_path / "multi"), _returns(tmp_path / "single")
    assert len(a) == 2 * 4 and [x[:2] for x in a] == [x[:2] for x in b]
    for x, y in zip(a, b):
        assert (abs(x[2] - y[2]) <= 1e-4 * max(1.0, abs(y[2]))
                and abs(x[3] - y[3]) <= 1e-4 * max(1.0, abs(y[3]))), (x, y)
    from esac_mjx import checkpoint
    for seed in range(4):
        multi_params, single_params = (
            checkpoint.load_params(str(tmp_path / d / "checkpoints"), seed_index=seed)[2]
            for d in ("multi", "single"))
        for x, y in zip(jax.tree_util.tree_leaves(multi_params),
                        jax.tree_util.tree_leaves(single_params), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5)
