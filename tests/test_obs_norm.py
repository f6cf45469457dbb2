"""Observation normalisation in the trainer: the running statistics against a float64 reference
of every observation the envs produced, the networks fed normalised inputs everywhere (acting,
updates, evaluation, the probe, make_policy, load_policy) while the replay keeps raw ones, and
an exact resume with the statistics in the checkpoint. One training run (an env whose
observations sit far from 0 at very different scales) serves every check."""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Wrapper

import esac_mjx
from esac_mjx import brax_compat, checkpoint, envs, presets
from esac_mjx.train import make_train, params_of, policy_factory, seed_keys, seed_slice

CFG = presets.get("quick", num_heads=2, hidden=(16, 16), critic_hidden=(16, 16), denoise_steps=4,
                  num_particles=4, num_mc=4, eval_candidates=4, batch_size=16, buffer_size=1000,
                  warmup_steps=8, alpha_delay=3, tide_window=16, normalize_observations=True)
ARGS = dict(num_envs=2, episode_length=10, num_evals=4, num_eval_envs=2, num_seeds=1, seed=3)
STEPS = 40   # 20 iterations of 2 envs, 4 epochs; the replay (40 slots) keeps every transition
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


class Stop(Exception):
    pass


def _train(env, directory, **kw):
    return esac_mjx.train(env, STEPS, config=CFG, native_metrics=True,
                          checkpoint_logdir=str(directory), **{**ARGS, **kw})


def _leaves(tree):
    return {jax.tree_util.keystr(p): np.asarray(x)
            for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """The 4-epoch run, and its last train state restored from its checkpoint."""
    env = OffsetEnv(envs.make_env("point_mass"))
    d = tmp_path_factory.mktemp("norm_full")
    make_policy, params, metrics = _train(env, d)
    kw = dict(num_envs=2, episode_length=10, num_timesteps=STEPS, num_eval_envs=2)
    trainer = make_train(CFG, env, **kw)
    meta = checkpoint.run_meta(CFG, env, 2, 10, 1, 3, STEPS, 4, 2)
    ts, step = checkpoint.restore(str(d), trainer.init(seed_keys(3, 1)), meta)
    assert step == 4
    plain = make_train(CFG.replace(normalize_observations=False), env, **kw)
    return dict(env=env, dir=d, make_policy=make_policy, params=params, metrics=metrics,
                trainer=trainer, plain=plain, ts=ts, meta=meta)


def _by_hand(stats, x):
    """What the networks must see: (x - mean) / std with the statistics as stored, in f32."""
    return ((np.asarray(x, np.float32) - np.asarray(stats.mean)) / np.asarray(stats.std))


def test_statistics_are_those_of_every_observation_produced(run):
    ts, m = run["ts"], run["metrics"]
    ss = jax.tree_util.tree_map(lambda x: np.asarray(x[0]), ts.seeds)
    stats, rb = ss.normalizer, ss.replay
    # every iteration's observations, warm-up included, and the replay holds them raw
    assert int(stats.count) == int(rb.size) == STEPS == int(ts.env_steps)
    seen = rb.obs.astype(np.float64)
    np.testing.assert_allclose(np.asarray(stats.mean), seen.mean(0), rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(np.asarray(stats.std), np.sqrt(seen.var(0)), rtol=1e-4)
    assert np.all(np.abs(np.asarray(stats.mean) - OFFSET) < 5 * SCALE), stats.mean
    assert np.asarray(stats.std)[1] > 10 * np.asarray(stats.std)[2]   # SCALE's spreads
    # trained on those inputs (train() raises on a non-finite loss or parameter)
    assert int(ts.grad_steps) > 0
    for k in ("critic_loss", "policy_loss", "q_mean", "eval_return_mean"):
        assert np.all(np.isfinite(m[k])), k
    # train() returns the statistics with the params, as the checkpoint holds them
    for k, v in _leaves(run["params"]["normalizer"]).items():
        np.testing.assert_array_equal(v[0], _leaves(stats)[k])


def test_networks_see_normalised_observations(run):
    tr, plain, ts = run["trainer"], run["plain"], run["ts"]
    ss = jax.tree_util.tree_map(lambda x: x[0], ts.seeds)
    stats = ss.normalizer
    # The trainer that does not normalise, given inputs normalised by hand, computes the same.
    rb = ss.replay
    by_hand = ss.replace(normalizer=None, replay=rb.replace(obs=_by_hand(stats, rb.obs),
                                                            next_obs=_by_hand(stats, rb.next_obs)))
    key, g = jax.random.PRNGKey(5), ts.grad_steps
    new, m = jax.jit(tr._update)(ss, key, g)
    update_plain = jax.jit(plain._update)
    want, m_want = update_plain(by_hand, key, g)
    for k in ("critic_loss", "q_mean", "target_mean", "policy_loss"):
        np.testing.assert_allclose(float(m[k].total), float(m_want[k].total), rtol=1e-5,
                                   err_msg=k)
    for a, b in zip(jax.tree_util.tree_leaves(new.agent), jax.tree_util.tree_leaves(want.agent)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(new.normalizer), jax.tree_util.tree_leaves(stats)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))   # read, never changed
    _, m_raw = update_plain(ss.replace(normalizer=None), key, g)   # raw inputs differ
    assert not np.isclose(float(m_raw["critic_loss"].total), float(m["critic_loss"].total),
                          rtol=1e-2)

    env_state = ss.env.state.replace(obs=_by_hand(stats, ss.env.state.obs))
    acted = jax.jit(tr._act)(ss, jnp.asarray(False), key)[0]
    acted_plain = jax.jit(plain._act)(ss.replace(normalizer=None,
                                                 env=ss.env._replace(state=env_state)),
                                      jnp.asarray(False), key)[0]
    np.testing.assert_allclose(np.asarray(acted), np.asarray(acted_plain), rtol=1e-5, atol=1e-6)

    probe = tr.probe_batch(ts)
    keys = seed_keys(9, 1)
    d = tr.diagnose(ts, ts.seeds.agent.critic_target, probe, keys)
    d_plain = plain.diagnose(ts.replace(seeds=ts.seeds.replace(normalizer=None)),
                             ts.seeds.agent.critic_target,
                             (_by_hand(stats, probe[0]), probe[1]), keys)
    for k in d:
        np.testing.assert_allclose(np.asarray(d[k]), np.asarray(d_plain[k]), rtol=1e-4,
                                   atol=1e-6, err_msg=k)


def test_policies_normalise_by_themselves(run):
    tr, plain, ts, params = run["trainer"], run["plain"], run["ts"], run["params"]
    p = seed_slice(params, 0)
    obs = OFFSET + SCALE * np.random.default_rng(0).normal(size=(3, 4))
    key = jax.random.PRNGKey(2)
    a = np.asarray(run["make_policy"](p, deterministic=True)(jnp.asarray(obs, jnp.float32),
                                                              key)[0])
    want = plain.agent.deterministic_action(p["policy"], p["critic"],
                                            _by_hand(p["normalizer"], obs), key)
    np.testing.assert_allclose(a, np.asarray(want), rtol=1e-5, atol=1e-6)
    loaded = checkpoint.load_policy(str(run["dir"]))   # esac-eval's policy, from disk alone
    np.testing.assert_allclose(np.asarray(loaded(jnp.asarray(obs, jnp.float32), key)), a,
                               rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match=r"params without 'normalizer' .*=True"):
        run["make_policy"]({k: v for k, v in p.items() if k != "normalizer"})
    with pytest.raises(ValueError, match=r"carry a 'normalizer' but .*=False"):
        policy_factory(plain)(p)
    # Brax's evaluation (through make_policy) plays the trainer's own evaluation episodes.
    keys = seed_keys(4, 1)
    ev = brax_compat.Evaluator(tr, policy_factory(tr), True)(params_of(tr, ts), keys)
    np.testing.assert_allclose(ev["returns"], np.asarray(tr.evaluate(ts, keys)), rtol=1e-5)


def test_resume_is_exact_with_the_statistics(run, tmp_path):
    calls = []

    def stop_after_two(step, metrics):
        calls.append(step)
        if len(calls) == 2:
            raise Stop()

    with pytest.raises(Stop):
        _train(run["env"], tmp_path, progress_fn=stop_after_two)
    assert sorted(os.listdir(tmp_path)) == ["1", "2"]
    _, params, m = _train(run["env"], tmp_path, restore_checkpoint_path=str(tmp_path))
    full, split = _leaves(run["params"]), _leaves(params)
    assert full.keys() == split.keys() and any(k.startswith("['normalizer']") for k in full)
    for k in full:
        np.testing.assert_array_equal(full[k], split[k], err_msg=k)
    for k in ("critic_loss", "policy_loss", "eval_return_mean"):
        np.testing.assert_array_equal(run["metrics"][k], m[k])
    like = run["trainer"].init(seed_keys(3, 1))
    a = _leaves(checkpoint.restore(str(tmp_path), like, run["meta"])[0])
    b = _leaves(run["ts"])
    assert a.keys() == b.keys() and any(".seeds.normalizer." in k for k in a)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # A run that does not normalise refuses this checkpoint by the field's name.
    meta = {**run["meta"], "config": {**run["meta"]["config"], "normalize_observations": False}}
    with pytest.raises(ValueError, match=r"config\.normalize_observations: checkpoint True vs "
                                         r"now False"):
        checkpoint.restore(str(tmp_path), like, meta)
