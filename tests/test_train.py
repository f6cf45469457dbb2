"""The trainer as a whole: tracing, seed axis, determinism, evaluation isolation, learning."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Wrapper
from conftest import TINY, TINY_SIZES, abstract_state

import esac_mjx
from esac_mjx import envs, presets
from esac_mjx.train import make_train, params_of, seed_keys


class CountingEnv(Wrapper):
    """Counts how often step/reset are traced (Python calls happen only while tracing)."""

    def __init__(self, env):
        super().__init__(env)
        self.steps = 0
        self.resets = 0

    def step(self, state, action):
        self.steps += 1
        return self.env.step(state, action)

    def reset(self, rng):
        self.resets += 1
        return self.env.reset(rng)


@pytest.fixture
def trainer(tiny_trainer):
    return tiny_trainer


def leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def run(trainer, seed, n, lengths=(20,)):
    ts = trainer.init(seed_keys(seed, n))
    ms = []
    for length in lengths:
        ts, m = trainer.epoch(ts, length)
        ms.append(jax.device_get(m))
    return ts, ms


HOST_OPS = ("callback", "infeed", "outfeed", "stablehlo.send", "stablehlo.recv")


def host_ops(lowered_text: str) -> list[str]:
    return [op for op in HOST_OPS if op in lowered_text]


def test_epoch_program_has_no_host_round_trip(trainer):
    assert host_ops(trainer._epoch.lower(abstract_state(trainer, 1), 20).as_text()) == []
    # the detector sees a host callback where there is one
    probe = jax.jit(lambda x: jax.pure_callback(np.sin, jax.ShapeDtypeStruct((2,), jnp.float32), x))
    assert host_ops(probe.lower(jnp.ones(2)).as_text()) == ["callback"]


def test_update_delays_of_one_need_no_conditional(trainer):
    """A lax.cond is a device-to-host read of its predicate on a GPU (XLA's conditional thunk), so
    the epoch program holds only the ones it needs: warm-up acting, learning on/off, and the
    policy delay's where above 1 (quick: policy_delay 2; SAC: 1). A generative actor's delayed
    temperature step (alpha_delay 3 here) is a select: its entropy is a function of alpha."""
    import re

    count = lambda tr: len(re.findall(r"stablehlo\.(?:case|if)\b", tr._epoch.trace(
        abstract_state(tr, 1), 2).lower().as_text()))
    assert trainer.cfg.policy_delay > 1 and trainer.cfg.alpha_delay > 1
    assert count(trainer) == 3
    sac = make_train(presets.get("quick_sac"), envs.make_env("point_mass_jax"), num_envs=2,
                     episode_length=10, num_timesteps=400, num_eval_envs=2)
    assert sac.cfg.policy_delay == sac.cfg.alpha_delay == 1
    assert count(sac) == 2


def test_seed_axis_equals_separate_runs(trainer):
    ts2, m2 = run(trainer, 3, 2)
    for i in range(2):
        ts1, m1 = run(trainer, 3 + i, 1)
        p2 = leaves(jax.tree_util.tree_map(lambda x: x[i], params_of(trainer, ts2)))
        p1 = leaves(jax.tree_util.tree_map(lambda x: x[0], params_of(trainer, ts1)))
        for a, b in zip(p1, p2):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(m1[0]["critic_loss"][0], m2[0]["critic_loss"][i], rtol=1e-4)
    # different seeds really differ
    a = leaves(params_of(trainer, ts2)["policy"])[0]
    assert not np.allclose(a[0], a[1])


def test_same_seed_is_bitwise_reproducible(trainer):
    ts_a, m_a = run(trainer, 7, 1)
    ts_b, m_b = run(trainer, 7, 1)
    for a, b in zip(leaves(ts_a), leaves(ts_b)):
        np.testing.assert_array_equal(a, b)
    for k in m_a[0]:
        np.testing.assert_array_equal(m_a[0][k], m_b[0][k])


def test_env_traced_once_per_compiled_epoch():
    # Its own trainer (the shared one may have compiled this epoch already); the programs are
    # the shared trainer's, so the compile itself comes from the persistent cache.
    env = CountingEnv(envs.make_env("point_mass_jax"))
    trainer = make_train(presets.get("quick", **TINY), env, **TINY_SIZES)
    run(trainer, 0, 1)
    assert env.steps == 1, "one compiled epoch must trace env.step exactly once"
    before, compiled = env.steps, trainer._epoch._cache_size()
    run(trainer, 5, 1, lengths=(20, 20))  # same shapes, and the state an epoch returns: no retrace
    assert env.steps == before
    assert trainer._epoch._cache_size() == compiled, "epoch 2 must reuse epoch 1's compiled program"


def test_evaluation_and_epoch_split_do_not_change_training(trainer):
    ts_one, _ = run(trainer, 11, 1, lengths=(20,))
    ts = trainer.init(seed_keys(11, 1))
    ts, _ = trainer.epoch(ts, 10)
    trainer.evaluate(ts, seed_keys(99, 1))
    ts, _ = trainer.epoch(ts, 10)
    assert int(ts.grad_steps) == int(ts_one.grad_steps) > 0
    for a, b in zip(leaves(ts_one), leaves(ts)):
        np.testing.assert_array_equal(a, b)


def test_training_updates_and_resets(trainer):
    ts, (m0, m) = run(trainer, 1, 1, lengths=(10, 20))  # the epoch programs other tests use
    assert int(ts.env_steps) == 60 and int(ts.grad_steps) == 60 // 2 - 8 // 2 + 1
    # episode_length 10 over 30 iterations of 2 envs
    assert m0["train_episodes"][0] + m["train_episodes"][0] >= 4
    # point_mass never terminates: every episode is truncated at exactly episode_length
    assert m0["train_episode_length"][0] == m["train_episode_length"][0] == 10.0
    assert np.isfinite(m["critic_loss"]).all() and m["policy_loss"][0] != 0.0
    assert 0 < int(ts.seeds.replay.size[0]) <= trainer.capacity


class FallsAfter(Wrapper):
    """Terminates each episode on its `n`-th step (a counter in the state's info)."""

    def __init__(self, env, n):
        super().__init__(env)
        self.n = n

    def reset(self, rng):
        st = self.env.reset(rng)
        return st.replace(info={**st.info, "t": jnp.zeros((), jnp.int32)})

    def step(self, state, action):
        t = state.info["t"] + 1
        st = self.env.step(state, action)
        return st.replace(done=(t >= self.n).astype(jnp.float32), info={**st.info, "t": t})


def test_episode_lengths_count_to_the_terminal_step():
    """Training and evaluation episodes that terminate on their 3rd step (time limit 10) read 3;
    the returns are those of `evaluate`."""
    tr = make_train(presets.get("quick", **TINY), FallsAfter(envs.make_env("point_mass_jax"), 3),
                    **TINY_SIZES)
    ts = tr.init(seed_keys(5, 2))
    ts, m = tr.epoch(ts, 12)
    np.testing.assert_array_equal(m["train_episode_length"], [3.0, 3.0])
    np.testing.assert_array_equal(m["train_episodes"], [8.0, 8.0])  # 2 envs x 12 steps / 3
    returns, lengths = tr.evaluate_stats(ts, seed_keys(9, 2))
    np.testing.assert_array_equal(lengths, np.full((2, TINY_SIZES["num_eval_envs"]), 3.0))
    np.testing.assert_array_equal(returns, tr.evaluate(ts, seed_keys(9, 2)))


# On the plain-JAX twin of point_mass (its dynamics are MJX's to float32 rounding: test_envs).
@pytest.mark.parametrize("preset,over,steps,threshold",
                         [("quick", dict(batch_size=64), 8_000, -40.0),
                          ("quick_sac", {}, 6_000, -25.0)])
def test_learns_point_mass(preset, over, steps, threshold, request):
    # A random policy scores about -80, an untrained deterministic one (it drifts off) about
    # -3000, a learned one -5..-25.
    if preset == "quick":  # its updates, not its compile, are the cost
        request.getfixturevalue("optimized_compile")
    _, params, m = esac_mjx.train("point_mass_jax", steps, config=presets.get(preset, **over),
                                  num_envs=4, episode_length=100, num_evals=2, num_eval_envs=8,
                                  native_metrics=True)
    assert float(m["eval_return_mean"][0]) > threshold, m["eval_return_mean"]
    assert jax.tree_util.tree_leaves(params["policy"])[0].shape[0] == 1  # seed axis kept


def test_skipping_idle_resets_is_the_same_function():
    """envs.step(skip_idle_reset=True) draws restart states only on steps where an episode ends;
    the default (drawn every step) must give the same rollout. Episodes of 3 steps over 7 steps
    include both kinds of step."""
    env = envs.make_env("point_mass_jax")
    _, d = envs.env_dims(env)
    acts = jax.random.uniform(jax.random.PRNGKey(1), (7, 3, d), minval=-1, maxval=1)

    def rollout(skip):
        def body(c, xs):
            a, k = xs
            c, tr, done, fin = envs.step(env, c, a, k, 3, skip_idle_reset=skip)
            return c, (c.state.obs, tr.next_obs, done, fin)
        c = envs.reset(env, jax.random.PRNGKey(0), 3)
        return jax.jit(lambda c: jax.lax.scan(
            body, c, (acts, jax.random.split(jax.random.PRNGKey(2), 7))))(c)[1]

    a, b = rollout(True), rollout(False)
    # some steps end no episode
    assert 0 < float(a[2].sum()) < 7 * 3 and not (a[2].sum(1) > 0).all()
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_reset_pool_restarts_from_pool_states():
    """envs.step(pool=...) restarts finished episodes from the pool's states and leaves running
    ones as the default step does. Episodes of 3 steps: steps 1-2 run on, step 3 restarts all."""
    env = envs.make_env("point_mass_jax")
    _, d = envs.env_dims(env)
    pool = jax.jit(lambda k: envs.reset_pool(env, k, 4))(jax.random.PRNGKey(5))
    acts = jax.random.uniform(jax.random.PRNGKey(1), (7, 3, d), minval=-1, maxval=1)

    def rollout(pool):
        def body(c, xs):
            a, k = xs
            c, tr, done, _ = envs.step(env, c, a, k, 3, pool=pool)
            return c, (c.state.obs, c.state.pipeline_state.q, done)
        c = envs.reset(env, jax.random.PRNGKey(0), 3)
        return jax.jit(lambda c: jax.lax.scan(
            body, c, (acts, jax.random.split(jax.random.PRNGKey(2), 7))))(c)[1]

    (obs, q, done), (obs0, _, done0) = rollout(pool), rollout(None)
    np.testing.assert_array_equal(np.asarray(done), np.asarray(done0))
    np.testing.assert_array_equal(np.asarray(obs[:2]), np.asarray(obs0[:2]))
    pool_q = np.asarray(pool.pipeline_state.q)
    restarted = np.argwhere(np.asarray(done) > 0)
    assert len(restarted) == 6
    for t, e in restarted:   # the state right after a restart is one of the pool's, obs and all
        j = np.flatnonzero((pool_q == np.asarray(q[t, e])).all(1))
        assert len(j) == 1, (t, e)
        np.testing.assert_array_equal(np.asarray(obs[t, e]), np.asarray(pool.obs[j[0]]))
    assert not np.allclose(np.asarray(obs[2]), np.asarray(obs0[2]))  # not the fresh-reset path


def test_trainer_restarts_from_the_seeds_fixed_reset_pool():
    """With cfg.reset_pool_size = P, restarts come from P reset states drawn from the seed's fixed
    reset_key: the first observation of every later episode in the replay, over two epochs, is
    one of them (and the fixed pool is why the epoch-split test holds with the pool on)."""
    env = envs.make_env("point_mass_jax")
    tr = make_train(presets.get("quick", **{**TINY, "reset_pool_size": 3}), env, num_envs=2,
                    episode_length=4, num_timesteps=400, num_eval_envs=1)
    ts = tr.init(seed_keys(0, 1))
    pool_obs = np.asarray(envs.reset_pool(env, ts.seeds.reset_key[0], 3).obs)
    ts, m = tr.epoch(ts, 6)
    ts, m = tr.epoch(ts, 6)
    rb = jax.device_get(ts.seeds.replay)
    obs = rb.obs[0, :24].reshape(12, 2, -1)
    ended = np.maximum(rb.terminal[0, :24], rb.truncation[0, :24]).reshape(12, 2)
    firsts = obs[1:][ended[:-1] > 0]
    assert len(firsts) == 4 and np.isfinite(float(m["critic_loss"][0]))
    for o in firsts:
        assert np.isclose(pool_obs, o, atol=1e-6).all(1).any(), (o, pool_obs)


def test_make_policy_takes_trains_params_and_seed_slices(trainer):
    """make_policy takes `train`'s params of one seed as they are (seed axis of 1) and
    seed_slice(params, i) of several; deterministic=True is the evaluation rule, the default
    (False) adds training's exploration."""
    from esac_mjx.train import policy_factory
    make_policy = policy_factory(trainer)
    obs = jax.random.normal(jax.random.PRNGKey(0), (3, trainer.obs_dim))
    key = jax.random.PRNGKey(1)
    two = jax.device_get(params_of(trainer, trainer.init(seed_keys(0, 2))))
    one = jax.tree_util.tree_map(lambda x: x[:1], two)
    p0 = esac_mjx.seed_slice(two, 0)
    want = trainer.agent.deterministic_action(p0["policy"], p0["critic"], obs, key)
    for params in (one, p0):
        det = make_policy(params, deterministic=True)
        np.testing.assert_allclose(np.asarray(det(obs, key)[0]), np.asarray(want), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(det(obs[0], key)[0]),
                                   np.asarray(det(obs[:1], key)[0][0]), rtol=1e-6)
    a = np.asarray(make_policy(one)(obs, key)[0])
    assert a.shape == want.shape and np.all(np.abs(a) <= 1) and not np.allclose(a, want)
    p1 = esac_mjx.seed_slice(two, 1)
    assert any(not np.allclose(u, v) for u, v in zip(leaves(p1["policy"]), leaves(p0["policy"])))
    with pytest.raises(ValueError, match=r"2 seeds; pick one with esac_mjx.seed_slice"):
        make_policy(two)
    with pytest.raises(ValueError, match="seed index 2 is out of range for 2"):
        esac_mjx.seed_slice(two, 2)
