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
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0 and "SAME" in r.stdout, (r.stdout[-2000:], r.stderr[-3000:])
