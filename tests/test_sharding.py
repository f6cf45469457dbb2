"""Seeds sharded over devices give the same results as on one device (forced host devices)."""
from __future__ import annotations

import os
import subprocess
import sys

SCRIPT = r"""
import jax, numpy as np
from esac_mjx import envs, presets
from esac_mjx.train import make_train, seed_keys
assert len(jax.devices()) == 4, jax.devices()
cfg = presets.get("quick", num_heads=2, hidden=(16, 16), critic_hidden=(16, 16), denoise_steps=4,
                  num_particles=4, num_mc=4, eval_candidates=4, batch_size=16, buffer_size=1000,
                  warmup_steps=8, alpha_delay=3, tide_window=16)
tr = make_train(cfg, envs.make_env("point_mass"), num_envs=2, episode_length=10, num_timesteps=200,
                num_eval_envs=2)
out = {}
for name, devs in (("four", jax.devices()), ("one", jax.devices()[:1])):
    ts = tr.init(seed_keys(0, 4), devices=devs)
    ts, m = tr.epoch(ts, 10)
    ts, m = tr.epoch(ts, 10)
    out[name] = (ts, m, tr.evaluate(ts, seed_keys(5, 4)))
    print(name, len(ts.seeds.agent.log_alpha.sharding.device_set))
assert len(out["four"][0].seeds.agent.log_alpha.sharding.device_set) == 4
for a, b in zip(jax.tree_util.tree_leaves(out["four"]), jax.tree_util.tree_leaves(out["one"])):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
print("SAME")
"""


def test_four_devices_equal_one():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env,
                       timeout=900)
    assert r.returncode == 0 and "SAME" in r.stdout, (r.stdout[-2000:], r.stderr[-3000:])


TINY = ["--env", "point_mass", "--preset", "quick", "--num-timesteps", "96", "--num-envs", "2",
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
    """jax.distributed over 2 CPU processes x 2 devices: the CLI's 4-seed run (checkpoints
    included) matches the same run in one process with 4 devices; only process 0 writes the log."""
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
    env4 = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    single = subprocess.run([*cmd, "--logdir", str(tmp_path / "single")], env=env4,
                            capture_output=True, text=True, timeout=900)
    for p, (out, err) in zip(procs, outs):
        assert p.returncode == 0, (out[-2000:], err[-3000:])
    assert single.returncode == 0, single.stderr[-3000:]
    assert os.listdir(tmp_path / "multi" / "checkpoints")
    a, b = _returns(tmp_path / "multi"), _returns(tmp_path / "single")
    assert len(a) == 2 * 4 and [x[:2] for x in a] == [x[:2] for x in b]
    for x, y in zip(a, b):
        assert (abs(x[2] - y[2]) <= 1e-4 * max(1.0, abs(y[2]))
                and abs(x[3] - y[3]) <= 1e-4 * max(1.0, abs(y[3]))), (x, y)
