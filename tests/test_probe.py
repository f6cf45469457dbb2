"""The diagnostics probe batch: drawn across the whole warm-up buffer when learning starts, fixed
afterwards, and kept by checkpoints (with or without the replay) so a resumed run probes the same
transitions."""
from __future__ import annotations

import jax
import numpy as np

from esac_mjx import checkpoint, envs, presets
from esac_mjx.train import PROBE_SIZE, make_train, seed_keys

# Warm-up of 200 env steps at 4 envs: 50 iterations fill 200 slots, far more than the probe's 64,
# so "the first 64 transitions" and "uniform over the buffer" are told apart.
CFG = presets.get("quick", num_heads=2, hidden=(16, 16), critic_hidden=(16, 16), denoise_steps=4,
                  num_particles=4, num_mc=4, eval_candidates=4, batch_size=16, buffer_size=1000,
                  warmup_steps=200, alpha_delay=3, tide_window=16)
ENVS, WARM_ITERS = 4, 50


def test_probe_drawn_across_buffer_fixed_and_checkpointed(tmp_path):
    tr = make_train(CFG, envs.make_env("point_mass_jax"), num_envs=ENVS, episode_length=10,
                    num_timesteps=400, num_eval_envs=2)
    ts = tr.init(seed_keys(3, 2))
    index = np.asarray(ts.seeds.probe.index)
    assert index.shape == (2, PROBE_SIZE)
    assert index.min() >= 0 and index.max() < WARM_ITERS * ENVS
    # Spread over the whole warm-up range, not its first slots; the two seeds draw differently.
    assert (index >= PROBE_SIZE).mean() > 0.5 and (index >= 150).any()
    assert not np.array_equal(index[0], index[1])

    # Epochs of one length (one compile): 4 x 10 iterations are still warm-up, nothing drawn;
    # the 50th iteration is the first learning one and draws the probe.
    for _ in range(4):
        ts, _ = tr.epoch(ts, 10)
    assert not tr.probe_ready(ts)
    assert not np.asarray(ts.seeds.probe.obs).any()
    ts, _ = tr.epoch(ts, 10)
    assert tr.probe_ready(ts)
    obs, act = (np.asarray(x) for x in tr.probe_batch(ts))
    rb_obs, rb_act = np.asarray(ts.seeds.replay.obs), np.asarray(ts.seeds.replay.action)
    for s in range(2):
        np.testing.assert_array_equal(obs[s], rb_obs[s][index[s]])
        np.testing.assert_array_equal(act[s], rb_act[s][index[s]])
    assert np.abs(obs).sum() > 0 and len(np.unique(act[0], axis=0)) > PROBE_SIZE // 2

    ts, _ = tr.epoch(ts, 10)                      # learning goes on: the probe stays put
    np.testing.assert_array_equal(np.asarray(ts.seeds.probe.obs), obs)
    np.testing.assert_array_equal(np.asarray(ts.seeds.probe.action), act)

    meta = checkpoint.run_meta(CFG, "point_mass_jax", ENVS, 10, 2, 3, 400, tr.obs_dim,
                               tr.action_dim)
    params = {"policy": ts.seeds.agent.policy_target}
    for with_replay in (True, False):
        d = tmp_path / f"ck_{with_replay}"
        m = checkpoint.manager(str(d), with_replay=with_replay)
        checkpoint.save(m, 1, ts, meta, params)
        m.close()
        fresh = tr.init(seed_keys(3, 2))
        restored, step = checkpoint.restore(str(d), fresh, meta)
        assert step == 1 and tr.probe_ready(restored)
        np.testing.assert_array_equal(np.asarray(restored.seeds.probe.obs), obs)
        np.testing.assert_array_equal(np.asarray(restored.seeds.probe.action), act)
        # The restored run goes on probing the same transitions.
        again, _ = tr.epoch(restored, 10)
        np.testing.assert_array_equal(np.asarray(again.seeds.probe.obs), obs)

    # Both head-cosine readings come out of the diagnostics on that probe.
    d = jax.device_get(tr.diagnose(ts, ts.seeds.agent.critic, tr.probe_batch(ts),
                                   seed_keys(0, 2)))
    for k in ("diag_head_cosine", "diag_head_cosine_state_mean"):
        assert d[k].shape == (2,) and np.all(np.abs(d[k]) <= 1 + 1e-6)
    assert not np.allclose(d["diag_head_cosine"], d["diag_head_cosine_state_mean"])
