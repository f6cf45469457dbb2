"""Acting rules and update steps of the agent on random inputs (no environment)."""
from __future__ import annotations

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
    st = ag.init(jax.random.PRNGKey(0))
    return cfg, ag, st


def batch(key, n=8):
    k = jax.random.split(key, 4)
    return Batch(jax.random.normal(k[0], (n, OBS)), jax.random.uniform(k[1], (n, ACT), minval=-1, maxval=1),
                 jax.random.normal(k[2], (n,)), jax.random.normal(k[3], (n, OBS)),
                 (jnp.arange(n) % 3 == 0).astype(jnp.float32))


def test_cross_head_predictions_equal_direct_evaluation():
    cfg, ag, st = make(num_heads=3)
    obs = jax.random.normal(jax.random.PRNGKey(1), (E, OBS))
    s = jnp.broadcast_to(obs[:, None], (E, cfg.num_particles, OBS))
    _, traj = sample_heads(ag.gen, ag.policy_net, st.policy, s, jax.random.PRNGKey(2),
                           (E, cfg.num_particles, ACT))
    got = np.asarray(xp.cross_head_predictions(ag.policy_net, st.policy, traj, obs))
    K, P = cfg.num_heads, traj.x.shape[1]
    for h in range(K):
        ph = jax.tree_util.tree_map(lambda p: p[h], st.policy)
        for c in range(K):
            for p in range(P):
                want = ag.policy_net.apply(ph, traj.x[c, p], traj.time[c, p], s)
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
    assert moved(st2.critic_target, st3.critic_target) and moved(st2.policy_target, st3.policy_target)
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
    a = np.asarray(ag.act(st, ex, obs, key)[0])
    s = jnp.broadcast_to(obs[:, None], (E, cfg.num_particles, OBS))
    cands, _ = sample_heads(ag.gen, ag.policy_net, st.policy_target, s, jax.random.split(key)[0],
                            (E, cfg.num_particles, ACT))
    for e, h in enumerate(np.asarray(ex.head)):
        q = [np.asarray(jax.vmap(ag.critic_net.apply, in_axes=(0, None, None))(
            jax.tree_util.tree_map(lambda p: p[int(c)][None], st.critic), s[e], cands[h, e]))[0]
            for c in np.asarray(ag.pairs[h])]
        want = np.asarray(cands[h, e])[np.argmax(np.minimum(q[0], q[1]))]
        np.testing.assert_allclose(a[e], want, rtol=1e-5, atol=1e-6)


def test_sac_act_and_update():
    cfg = presets.get("quick_sac", batch_size=8)
    ag = Agent(cfg, OBS, ACT, total_updates=10)
    st = ag.init(jax.random.PRNGKey(0))
    a, _, _ = ag.act(st, ag.init_explore(jax.random.PRNGKey(1), E), jnp.ones((E, OBS)), jax.random.PRNGKey(2))
    assert a.shape == (E, ACT)
    st2, m = ag.critic_step(st, batch(jax.random.PRNGKey(3)), jax.random.PRNGKey(4))
    st3, mp = ag.policy_step(st2, batch(jax.random.PRNGKey(3)), jax.random.PRNGKey(5))
    assert np.isfinite(float(mp["policy_loss"])) and np.isfinite(float(mp["log_prob"]))


def test_shared_critic_gives_identical_weights_independent_differs():
    """Theorem 1's premise: with critic_mode='shared' every head's importance weights coincide."""
    from esac_mjx import losses
    for mode, same in (("shared", True), ("independent", False)):
        cfg, ag, st = make(num_heads=3, critic_mode=mode)
        s = jax.random.normal(jax.random.PRNGKey(1), (6, OBS))
        cands = jax.random.uniform(jax.random.PRNGKey(2), (6, 8, ACT), minval=-1, maxval=1)
        K = cfg.num_heads
        sK = jnp.broadcast_to(s[None, :, None], (K, 6, 8, OBS))
        q = losses.pair_min_q(ag.critic_net, st.critic, ag.pairs, sK, jnp.broadcast_to(cands, (K, 6, 8, ACT)))
        w = np.asarray(losses.importance_weights(q, 1.0, 5.0))
        assert np.allclose(w[0], w[1]) and np.allclose(w[1], w[2]) if same else not np.allclose(w[0], w[1])
