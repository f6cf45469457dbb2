"""Observation normalisation in the trainer: the running statistics against a float64 reference
of every observation the envs produced, the networks fed normalised inputs everywhere (acting,
updates, evaluation, the probe, make_policy, load_policy) while the replay keeps raw ones, and
an exact resume with the statistics in the checkpoint. One training run (an env whose
observations sit far from 0 at very different scales) serves every check."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Wrapper

from esac_mjx import brax_compat, checkpoint, envs, presets
from esac_mjx.train import make_train, params_of, policy_factory, seed_keys, seed_slice

CFG = presets.get("quick", num_heads=2, hidden=(16, 16), critic_hidden=(16, 16), denoise_steps=4,
                  num_particles=4, num_mc=4, eval_candidates=4, batch_size=16, buffer_size=1000,
                  warmup_steps=8, alpha_delay=3, tide_window=16, normalize_observations=True)
KW = dict(num_envs=2, episode_length=10, num_timesteps=40, num_eval_envs=2)
EPOCHS, LENGTH = 4, 5   # 20 iterations of 2 envs: the replay (40 slots) keeps every transition
OFFSET = np.array([300.0, -200.0, 100.0, 50.0])
SCALE = np.array([1.0, 10.0, 0.1, 3.0])


class OffsetEnv(Wrapper):
    """point_mass with observations scale * obs + offset: raw inputs no network should see."""

    def reset(self, rng):
        st = self.env.reset(rng)
        return st.replace(obs=st.obs * SCALE + OFFSET)

    def step(self, state, action):
        st = self.env.step(state.replace(obs=(state.obs - OFFSET) / SCALE), action)
        return st.replace(obs=st.obs * SCALE + OFFSET)


def _leaves(tree):
    return {jax.tree_util.keystr(p): np.asarray(x)
            for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _epochs(trainer, ts, n):
    for _ in range(n):
        ts, m = trainer.epoch(ts, LENGTH)
    return ts, jax.device_get(m)


def _save(directory, step, trainer, ts, meta):
    mgr = checkpoint.manager(str(directory))
    checkpoint.save(mgr, step, ts, meta, params_of(trainer, ts))
    mgr.close()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The 4-epoch run (its last state also checkpointed), and the trainer that does not
    normalise, with the same networks."""
    env = OffsetEnv(envs.make_env("point_mass_jax"))
    trainer = make_train(CFG, env, **KW)
    meta = checkpoint.run_meta(CFG, env, 2, 10, 1, 3, KW["num_timesteps"], 4, 2)
    ts, metrics = _epochs(trainer, trainer.init(seed_keys(3, 1)), EPOCHS)
    d = tmp_path_factory.mktemp("norm_full")
    _save(d, EPOCHS, trainer, ts, meta)
    plain = make_train(CFG.replace(normalize_observations=False), env, **KW)
    return dict(env=env, dir=d, metrics=metrics, trainer=trainer, plain=plain, ts=ts, meta=meta)


def _by_hand(stats, x):
    """What the networks must see: (x - mean) / std with the statistics as stored, in f32."""
    return ((np.asarray(x, np.float32) - np.asarray(stats.mean)) / np.asarray(stats.std))


def test_statistics_are_those_of_every_observation_produced(run):
    ts, m = run["ts"], run["metrics"]
    ss = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), ts.seeds)
    stats, rb = ss.normalizer, ss.replay
    # every iteration's observations, warm-up included, and the replay holds them raw
    assert int(stats.count) == int(rb.size) == EPOCHS * LENGTH * 2 == int(ts.env_steps)
    seen = rb.obs.astype(np.float64)
    np.testing.assert_allclose(np.asarray(stats.mean), seen.mean(0), rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(np.asarray(stats.std), np.sqrt(seen.var(0)), rtol=1e-4)
    assert np.all(np.abs(np.asarray(stats.mean) - OFFSET) < 5 * SCALE), stats.mean
    assert np.asarray(stats.std)[1] > 10 * np.asarray(stats.std)[2]   # SCALE's spreads
    # trained on those inputs, finitely
    assert int(ts.grad_steps) > 0 and bool(np.all(m["params_finite"]))
    assert np.all(m["first_nonfinite_iter"] == LENGTH)
    for k in ("critic_loss", "policy_loss", "q_mean", "alpha_loss"):
        assert np.all(np.isfinite(m[k])) and np.any(m[k] != 0), k
    # the params that train() returns and checkpoints hold carry the statistics
    for k, v in _leaves(params_of(run["trainer"], ts)["normalizer"]).items():
        np.testing.assert_array_equal(v[0], _leaves(stats)[k])


def _identity(stats):
    """Statistics under which normalising changes nothing ((x - 0) / 1 == x exactly): the same
    compiled programs then run on inputs normalised by hand."""
    return stats.replace(mean=jnp.zeros_like(stats.mean), std=jnp.ones_like(stats.std))


def test_networks_see_normalised_observations(run):
    tr, ts = run["trainer"], run["ts"]
    ss = jax.tree_util.tree_map(lambda x: x[0], ts.seeds)
    stats, rb = ss.normalizer, ss.replay
    # The updates on the raw replay equal those on a replay normalised by hand.
    by_hand = ss.replace(normalizer=_identity(stats),
                         replay=rb.replace(obs=_by_hand(stats, rb.obs),
                                           next_obs=_by_hand(stats, rb.next_obs)))
    key, g = jax.random.PRNGKey(5), ts.grad_steps
    update = jax.jit(tr._update)
    new, m = update(ss, key, g)
    want, m_want = update(by_hand, key, g)
    for k in ("critic_loss", "q_mean", "target_mean", "policy_loss"):
        np.testing.assert_allclose(float(m[k].total), float(m_want[k].total), rtol=1e-5,
                                   err_msg=k)
    for a, b in zip(jax.tree_util.tree_leaves(new.agent), jax.tree_util.tree_leaves(want.agent)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(new.normalizer), jax.tree_util.tree_leaves(stats)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))   # read, never changed
    _, m_raw = update(ss.replace(normalizer=_identity(stats)), key, g)   # raw inputs differ
    assert not np.isclose(float(m_raw["critic_loss"].total), float(m["critic_loss"].total),
                          rtol=1e-2)

    env_state = ss.env.state.replace(obs=_by_hand(stats, ss.env.state.obs))
    act = jax.jit(tr._act)
    acted = act(ss, jnp.asarray(False), key)[0]
    ss_by_hand = ss.replace(normalizer=_identity(stats), env=ss.env._replace(state=env_state))
    acted_by_hand = act(ss_by_hand, jnp.asarray(False), key)[0]
    np.testing.assert_allclose(np.asarray(acted), np.asarray(acted_by_hand), rtol=1e-5,
                               atol=1e-6)
    acted_raw = act(ss.replace(normalizer=_identity(stats)), jnp.asarray(False), key)[0]
    assert not np.allclose(np.asarray(acted_raw), np.asarray(acted), atol=1e-3)

    probe, keys, critic0 = tr.probe_batch(ts), seed_keys(9, 1), ts.seeds.agent.critic_target
    d = tr.diagnose(ts, critic0, probe, keys)
    seeds = ts.seeds.replace(normalizer=jax.vmap(_identity)(ts.seeds.normalizer))
    d_by_hand = tr.diagnose(ts.replace(seeds=seeds), critic0,
                            (_by_hand(stats, probe[0]), probe[1]), keys)
    for k in d:
        np.testing.assert_allclose(np.asarray(d[k]), np.asarray(d_by_hand[k]), rtol=1e-4,
                                   atol=1e-6, err_msg=k)


def test_policies_normalise_by_themselves(run):
    tr, plain, ts = run["trainer"], run["plain"], run["ts"]
    p = seed_slice(jax.device_get(params_of(tr, ts)), 0)
    make_policy = policy_factory(tr)
    obs = OFFSET + SCALE * np.random.default_rng(0).normal(size=(3, 4))
    key = jax.random.PRNGKey(2)
    policy = make_policy(p, deterministic=True)
    a = np.asarray(policy(jnp.asarray(obs, jnp.float32), key)[0])
    want = plain.agent.deterministic_action(p["policy"], p["critic"],
                                            _by_hand(p["normalizer"], obs), key)
    np.testing.assert_allclose(a, np.asarray(want), rtol=1e-5, atol=1e-6)
    loaded = checkpoint.load_policy(str(run["dir"]))   # esac-eval's policy, from disk alone
    np.testing.assert_allclose(np.asarray(loaded(jnp.asarray(obs, jnp.float32), key)), a,
                               rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"params without 'normalizer' .*=True"):
        make_policy({k: v for k, v in p.items() if k != "normalizer"})
    with pytest.raises(ValueError, match=r"carry a 'normalizer' but .*=False"):
        policy_factory(plain)(p)
    # Brax's evaluation (through make_policy) plays the trainer's own evaluation episodes.
    keys = seed_keys(4, 1)
    ev = brax_compat.Evaluator(tr, policy_factory(tr), True)(params_of(tr, ts), keys)
    np.testing.assert_allclose(ev["returns"], np.asarray(tr.evaluate(ts, keys)), rtol=1e-5)


def test_resume_is_exact_with_the_statistics(run, tmp_path):
    tr, meta = run["trainer"], run["meta"]
    ts, _ = _epochs(tr, tr.init(seed_keys(3, 1)), EPOCHS // 2)
    _save(tmp_path, EPOCHS // 2, tr, ts, meta)
    like = tr.init(seed_keys(3, 1))
    ts, step = checkpoint.restore(str(tmp_path), like, meta)
    assert step == EPOCHS // 2 and int(ts.seeds.normalizer.count[0]) == EPOCHS // 2 * LENGTH * 2
    ts, m = _epochs(tr, ts, EPOCHS - EPOCHS // 2)
    split, full = _leaves(ts), _leaves(run["ts"])
    assert split.keys() == full.keys() and any(".seeds.normalizer." in k for k in full)
    for k in full:
        np.testing.assert_array_equal(split[k], full[k], err_msg=k)
    for k in ("critic_loss", "policy_loss", "q_mean"):
        np.testing.assert_array_equal(m[k], run["metrics"][k])
    # A run that does not normalise refuses such a checkpoint by the field's name.
    other = {**meta, "config": {**meta["config"], "normalize_observations": False}}
    with pytest.raises(ValueError, match=r"config\.normalize_observations: checkpoint True vs "
                                         r"now False"):
        checkpoint.restore(str(run["dir"]), like, other)
