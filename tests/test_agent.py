"""Acting rules and update steps of the agent on random inputs (no environment)."""
from __future__ import annotations

import contextlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from esac_mjx import exploration as xp
from esac_mjx import presets
from esac_mjx.agent import Agent, Batch
from esac_mjx.backbones import sample_heads

OBS, ACT, E = 5, 3, 4
TINY = dict(hidden=(16, 16), critic_hidden=(16, 16), denoise_steps=4, num_particles=4, num_mc=4,
            eval_candidates=4, batch_size=8, tide_window=8)


def make(**over):
    cfg = presets.get("quick", **{**TINY, **over})
    ag = Agent(cfg, OBS, ACT, total_updates=100)
    st = jax.jit(ag.init)(jax.random.PRNGKey(0))  # one compile, where eager init runs dozens
    return cfg, ag, st


def batch(key, n=8):
    k = jax.random.split(key, 4)
    return Batch(jax.random.normal(k[0], (n, OBS)),
                 jax.random.uniform(k[1], (n, ACT), minval=-1, maxval=1),
                 jax.random.normal(k[2], (n,)), jax.random.normal(k[3], (n, OBS)),
                 (jnp.arange(n) % 3 == 0).astype(jnp.float32))


def test_cross_head_predictions_equal_direct_evaluation():
    cfg, ag, st = make(num_heads=3)
    obs = jax.random.normal(jax.random.PRNGKey(1), (E, OBS))
    s = jnp.broadcast_to(obs[:, None], (E, cfg.num_particles, OBS))
    _, traj = jax.jit(lambda k: sample_heads(ag.gen, ag.policy_net, st.policy, s, k,
                                             (E, cfg.num_particles, ACT)))(jax.random.PRNGKey(2))
    got = np.asarray(jax.jit(lambda tr: xp.cross_head_predictions(ag.policy_net, st.policy, tr,
                                                                  obs))(traj))
    K, P = cfg.num_heads, traj.x.shape[1]
    apply = jax.jit(ag.policy_net.apply)  # one compile for the K x K x P reference calls
    for h in range(K):
        ph = jax.tree_util.tree_map(lambda p: p[h], st.policy)
        for c in range(K):
            for p in range(P):
                want = apply(ph, traj.x[c, p], traj.time[c, p], s)
                np.testing.assert_allclose(got[h, c, p], np.asarray(want), rtol=1e-5, atol=1e-6)
    # the diagonal is the chain's own prediction
    np.testing.assert_allclose(got[np.arange(K), np.arange(K)], np.asarray(traj.pred), rtol=1e-6)


@pytest.mark.parametrize("over", [
    dict(exploration="tide"), dict(exploration="ucb"), dict(exploration="thompson"),
    dict(exploration="best_of_n"), dict(exploration="sample"),
    dict(backbone="diffusion", exploration="tide", policy_candidates="reverse"),
    dict(num_heads=1, backbone="diffusion", exploration="best_of_n"),
    dict(critic_mode="shared", bootstrap="per_sample"),
])
def test_act_and_update_run_and_move_params(over):
    cfg, ag, st = make(**over)
    ex = ag.init_explore(jax.random.PRNGKey(3), E)
    obs = jax.random.normal(jax.random.PRNGKey(4), (E, OBS))
    a, ex2, info = jax.jit(ag.act)(st, ex, obs, jax.random.PRNGKey(5))
    assert a.shape == (E, ACT) and bool(jnp.all(jnp.abs(a) <= 1.0))
    if cfg.exploration == "tide":
        assert int(ex2.ring.ptr) == E % cfg.tide_window and float(ex2.ring.stats[:, 0].sum()) > 0
        assert float(info["tide_rho"]) == 0.0  # the ring was empty before this decision
    b = batch(jax.random.PRNGKey(6))
    st2, m = jax.jit(ag.critic_step)(st, b, jax.random.PRNGKey(7))
    st3, mp = jax.jit(ag.policy_step)(st2, b, jax.random.PRNGKey(8))
    st4, _ = jax.jit(ag.alpha_step)(st3, b, jax.random.PRNGKey(9))
    assert np.isfinite(float(m["critic_loss"])) and np.isfinite(float(mp["policy_loss"]))
    moved = lambda x, y: any(not np.allclose(u, v) for u, v in
                             zip(jax.tree_util.tree_leaves(x), jax.tree_util.tree_leaves(y)))
    assert moved(st.critic, st2.critic) and moved(st2.policy, st3.policy)
    assert (moved(st2.critic_target, st3.critic_target)
            and moved(st2.policy_target, st3.policy_target))
    assert float(st4.log_alpha) != float(st3.log_alpha)
    det = jax.jit(ag.deterministic_action)(st.policy_target, st.critic, obs, jax.random.PRNGKey(1))
    assert det.shape == (E, ACT)


def test_thompson_acts_with_each_envs_own_head():
    """noise_scale 0: env e's action is the best, by its head's own pair-min Q, of that head's
    candidates (reference: each head's chain run alone, scored with numpy)."""
    cfg, ag, st = make(num_heads=3, exploration="thompson", noise_scale=0.0)
    ex = ag.init_explore(jax.random.PRNGKey(3), E)
    ex = ex.replace(head=jnp.asarray([2, 0, 1, 2])[:E])
    obs = jax.random.normal(jax.random.PRNGKey(4), (E, OBS))
    key = jax.random.PRNGKey(5)
    a = np.asarray(jax.jit(ag.act)(st, ex, obs, key)[0])
    s = jnp.broadcast_to(obs[:, None], (E, cfg.num_particles, OBS))
    k_chain = jax.random.split(key, 3)[0]  # act: chains, noise, rule = split(key, 3)
    cands, _ = jax.jit(lambda p: sample_heads(ag.gen, ag.policy_net, p, s, k_chain,
                                              (E, cfg.num_particles, ACT)))(st.policy_target)
    q_of = jax.jit(lambda c, e, h: ag.critic_net.apply(  # one compile for every (env, critic)
        jax.tree_util.tree_map(lambda p: p[c], st.critic), s[e], cands[h, e]))
    for e, h in enumerate(np.asarray(ex.head)):
        q = [np.asarray(q_of(int(c), e, int(h))) for c in np.asarray(ag.pairs[h])]
        want = np.asarray(cands[h, e])[np.argmax(np.minimum(q[0], q[1]))]
        np.testing.assert_allclose(a[e], want, rtol=1e-5, atol=1e-6)


def test_sac_act_and_update():
    cfg = presets.get("quick_sac", batch_size=8, hidden=(16, 16), critic_hidden=(16, 16))
    ag = Agent(cfg, OBS, ACT, total_updates=10)
    st = jax.jit(ag.init)(jax.random.PRNGKey(0))  # jitted: eager dispatch costs far more here
    a, _, _ = jax.jit(ag.act)(st, ag.init_explore(jax.random.PRNGKey(1), E), jnp.ones((E, OBS)),
                              jax.random.PRNGKey(2))
    assert a.shape == (E, ACT) and bool(jnp.all(jnp.abs(a) <= 1.0))
    st2, m = jax.jit(ag.critic_step)(st, batch(jax.random.PRNGKey(3)), jax.random.PRNGKey(4))
    st3, mp = jax.jit(ag.policy_step)(st2, batch(jax.random.PRNGKey(3)), jax.random.PRNGKey(5))
    assert np.isfinite(float(m["critic_loss"])) and np.isfinite(float(mp["policy_loss"]))
    assert np.isfinite(float(mp["log_prob"]))


def test_shared_critic_gives_identical_weights_independent_differs():
    """Theorem 1's premise: with critic_mode='shared' every head's importance weights coincide."""
    from esac_mjx import critics, losses
    for mode, same in (("shared", True), ("independent", False)):
        cfg, ag, st = make(num_heads=3, critic_mode=mode)
        s = jax.random.normal(jax.random.PRNGKey(1), (6, OBS))
        cands = jax.random.uniform(jax.random.PRNGKey(2), (6, 8, ACT), minval=-1, maxval=1)
        K = cfg.num_heads
        sK = jnp.broadcast_to(s[None, :, None], (K, 6, 8, OBS))
        q = critics.pair_min_q(ag.critic_net, st.critic, ag.pairs, sK,
                               jnp.broadcast_to(cands, (K, 6, 8, ACT)))
        w = np.asarray(losses.importance_weights(q, 1.0, 5.0))
        assert (np.allclose(w[0], w[1]) and np.allclose(w[1], w[2]) if same
                else not np.allclose(w[0], w[1]))


def test_eval_reduce_auto_is_min_at_one_head_and_mean_above():
    """Deterministic evaluation: the pooled candidates' argmax of min_c Q_c (SDAC's rule, 'auto'
    at K = 1) or mean_c Q_c ('auto' at K >= 2), against a numpy reference on the same draws."""
    E2, n = 16, 8
    obs = jax.random.normal(jax.random.PRNGKey(4), (E2, OBS))
    key = jax.random.PRNGKey(1)
    for over, auto in ((dict(num_heads=1, backbone="diffusion", exploration="best_of_n"), "min"),
                       (dict(num_heads=3), "mean")):
        cfg, ag, st = make(eval_candidates=n, **over)
        s = jnp.broadcast_to(obs[:, None], (E2, n, OBS))
        cands, _ = jax.jit(lambda p: sample_heads(ag.gen, ag.policy_net, p, s, key,
                                                  (E2, n, ACT)))(st.policy_target)
        sK = jnp.broadcast_to(s, cands.shape[:-1] + (OBS,))
        q_of = jax.jit(lambda c: ag.critic_net.apply(
            jax.tree_util.tree_map(lambda p: p[c], st.critic), sK, cands))
        q = np.stack([np.asarray(q_of(c), np.float64)
                      for c in range(cfg.num_critics)])                       # (C, K, E, n)
        cands = np.asarray(cands)                                             # (K, E, n, d)
        flat = cands.transpose(1, 0, 2, 3).reshape(E2, -1, ACT)
        want = {}
        for name, red in (("mean", q.mean(0)), ("min", q.min(0))):
            best = red.transpose(1, 0, 2).reshape(E2, -1).argmax(-1)
            want[name] = flat[np.arange(E2), best]
        assert not np.allclose(want["mean"], want["min"])  # the two rules pick differently here
        for rule in ("auto", "mean", "min"):
            a = Agent(cfg.replace(eval_reduce=rule), OBS, ACT, 100)
            got = jax.jit(a.deterministic_action)(st.policy_target, st.critic, obs, key)
            np.testing.assert_allclose(np.asarray(got), want[auto if rule == "auto" else rule],
                                       rtol=1e-5, atol=1e-6, err_msg=f"{over} {rule}")


@contextlib.contextmanager
def recorded_keys():
    """Every key that esac_mjx code passes to a jax.random function while tracing, as
    (key identity, function, extra args). A traced key is known by its tracer object (kept alive
    so no id is reused), a concrete one by its value."""
    uses, alive = [], []
    names = ("split", "fold_in", "normal", "uniform", "randint", "bernoulli", "permutation")
    originals = {n: getattr(jax.random, n) for n in names}

    def wrap(name, fn):
        def recording(key, *args, **kw):
            if sys._getframe(1).f_globals.get("__name__", "").startswith("esac_mjx"):
                traced = isinstance(key, jax.core.Tracer)
                alive.append(key)
                uses.append((id(key) if traced else np.asarray(key).tobytes(), name, repr(args)))
            return fn(key, *args, **kw)
        return recording

    for n, fn in originals.items():
        setattr(jax.random, n, wrap(n, fn))
    try:
        yield uses
    finally:
        for n, fn in originals.items():
            setattr(jax.random, n, fn)


def assert_each_key_used_once(uses):
    """A key feeds one consumer; several fold_ins of distinct data are the one exception. With
    partitionable threefry split(k, n)[i] == fold_in(k, i), so a key both split and folded (or
    sampled from) gives two consumers the same stream."""
    by_key: dict = {}
    for key, name, args in uses:
        by_key.setdefault(key, []).append((name, args))
    for calls in by_key.values():
        folds = [c for c in calls if c[0] == "fold_in"]
        ok = len(calls) == 1 or (len(folds) == len(calls) and len(set(folds)) == len(folds))
        assert ok, f"one key used by {calls}"


class KeyEnv:
    """A stand-in env without physics whose state keeps the key that reset it."""
    action_size = ACT

    def reset(self, rng):
        from brax.envs.base import State
        z = jnp.zeros(())
        return State(None, jax.random.normal(rng, (OBS,)), z, z, {}, {"reset_rng": rng})


def test_each_key_feeds_one_consumer():
    """The stochastic policy (its chains, noise, rule and fresh exploration state), the 'sample'
    rule's head draw and a seed's init (envs, restart pool) each draw from keys of their own;
    checked on the traced programs (jax.make_jaxpr: no compile). The restart pool's key and its
    states' keys are no env's first reset key (reset_key once equalled env 1's)."""
    from esac_mjx import envs
    from esac_mjx.train import make_train, policy_factory
    obs = jax.random.normal(jax.random.PRNGKey(4), (E, OBS))
    cfg, _, st = make()
    for rule in ("tide", "thompson", "sample"):
        ag = Agent(cfg.replace(exploration=rule), OBS, ACT, 100)

        def act(st, k_ex, k_act):
            return ag.act(st, ag.init_explore(k_ex, E), obs, k_act)

        with recorded_keys() as uses:
            jax.make_jaxpr(ag.explore_action)(ag.policy_params(st), obs, jax.random.PRNGKey(5))
            jax.make_jaxpr(act)(st, jax.random.PRNGKey(3), jax.random.PRNGKey(6))
        assert len(uses) >= 8, uses
        assert_each_key_used_once(uses)

    env = KeyEnv()
    tr = make_train(cfg, env, num_envs=E, episode_length=10, num_timesteps=100, num_eval_envs=2)

    def seed_and_pool(key):
        ss = tr.init_seed(key)
        return ss, envs.reset_pool(env, ss.reset_key, 8)

    def seed_then_act(key):
        ss, pool = seed_and_pool(key)
        policy = policy_factory(tr)(tr.agent.policy_params(ss.agent))
        return pool, policy(ss.env.state.obs, ss.key)

    with recorded_keys() as uses:
        jax.make_jaxpr(seed_then_act)(jax.random.PRNGKey(0))
    assert_each_key_used_once(uses)
    ss, pool = jax.jit(seed_and_pool)(jax.random.PRNGKey(0))
    firsts = {np.asarray(k).tobytes() for k in ss.env.state.info["reset_rng"]}
    assert len(firsts) == E and np.asarray(ss.reset_key).tobytes() not in firsts
    assert not firsts & {np.asarray(k).tobytes() for k in pool.info["reset_rng"]}


def test_stochastic_policy_noise_is_independent_of_the_chains():
    """make_policy(deterministic=False): with zero policy nets a flow head's draw is its clipped
    initial latent, so the noise z = (a_noisy - a_clean) / std must not repeat the latents of the
    chosen candidate (it did when the noise key was head 1's chain key)."""
    from esac_mjx import envs
    from esac_mjx.train import make_train, policy_factory
    n_env, scale = 256, 1e-3
    over = dict(TINY, num_heads=2, exploration="best_of_n", num_particles=1, eval_candidates=1,
                init_alpha=1.0)
    out = []
    for noise in (0.0, scale):
        tr = make_train(presets.get("quick", **over, noise_scale=noise),
                        envs.make_env("point_mass_jax"), num_envs=2, episode_length=10,
                        num_timesteps=100, num_eval_envs=2)
        st = jax.jit(tr.agent.init)(jax.random.PRNGKey(0))
        params = {"policy": jax.tree_util.tree_map(jnp.zeros_like, st.policy_target),
                  "critic": st.critic, "log_alpha": st.log_alpha}
        policy = jax.jit(policy_factory(tr)(params, deterministic=False))
        obs = jax.random.normal(jax.random.PRNGKey(1), (n_env, tr.obs_dim))
        out.append(np.asarray(policy(obs, jax.random.PRNGKey(2))[0]))
    clean, noisy = out
    inside = np.abs(clean) < 0.99          # neither the latent nor the noisy action was clipped
    z = ((noisy - clean) / scale)[inside]
    assert inside.mean() > 0.5 and 0.7 < z.std() < 1.3
    assert np.mean(np.isclose(z, clean[inside], atol=1e-2)) < 0.05
    assert abs(np.corrcoef(z, clean[inside])[0, 1]) < 0.2


@pytest.mark.parametrize("preset", ["quick", "quick_sac"])
def test_flat_optimizer_takes_the_same_steps(preset):
    """optax.flatten around Adam: one flat moment vector a network, and after critic, policy and
    temperature steps the parameters of per-array Adam to float rounding (XLA fuses the two
    differently; the arithmetic is elementwise either way)."""
    base = presets.get(preset, hidden=(16, 16), critic_hidden=(16, 16), batch_size=8,
                       alpha_delay=1)
    k = jax.random.split(jax.random.PRNGKey(7), 4)
    b = Batch(jax.random.normal(k[0], (8, 4)), jax.random.uniform(k[1], (8, 2), minval=-1),
              jax.random.normal(k[2], (8,)), jax.random.normal(k[3], (8, 4)), jnp.zeros(8))
    out = []
    for flat in (False, True):
        ag = Agent(base.replace(flat_optimizer=flat), 4, 2, 100)
        st = ag.init(jax.random.PRNGKey(1))
        step = jax.jit(lambda s, key: ag.alpha_step(*ag.policy_step(
            ag.critic_step(s, b, key)[0], b, key)[:1], b, key)[0])
        for i in range(3):
            st = step(st, jax.random.PRNGKey(10 + i))
        out.append(st)
        mu = [x for x in jax.tree_util.tree_leaves(st.critic_opt) if x.ndim]
        assert (len(mu) == 2 and mu[0].ndim == 1) if flat else len(mu) > 2
    plain, flat = out
    for name in ("policy", "critic", "critic_target", "policy_target", "log_alpha"):
        for x, y in zip(jax.tree_util.tree_leaves(getattr(flat, name)),
                        jax.tree_util.tree_leaves(getattr(plain, name)), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-7)
    moved = jax.tree_util.tree_leaves(plain.policy)[0] - jax.tree_util.tree_leaves(
        Agent(base, 4, 2, 100).init(jax.random.PRNGKey(1)).policy)[0]
    assert float(jnp.abs(moved).max()) > 0       # the steps moved the parameters
