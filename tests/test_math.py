"""Each formula of docs/algorithm.md against an independent numpy float64 reference.

The references below are written from the formulas, not by calling the function under test; where a
function draws its own randomness, the test only re-draws the same jax.random numbers (documented
key splits) and does the arithmetic in numpy. Tolerances are for float32 (~1e-5 relative).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy_reference import (
    ATOL,
    RTOL,
    critic_setup,
    f32,
    init_stacked,
    np64,
    np_critic,
    np_softmax,
    rng,
    tree_rel_diff,
)

from esac_mjx import critics, exploration, losses, networks, replay
from esac_mjx.backbones import gaussian
from esac_mjx.config import ESACConfig


# ----------------------------------------------------------------------------- 1. pairing
@pytest.mark.parametrize("K", [2, 3, 4, 5, 6])
def test_circular_pairs(K):
    got = np.asarray(critics.circular_pairs(K))
    want = np.array([[k, (k + 1) % K] for k in range(K)])
    np.testing.assert_array_equal(got, want)


def test_circular_pairs_single_head_is_twin_critics():
    np.testing.assert_array_equal(np.asarray(critics.circular_pairs(1)), [[0, 1]])


@pytest.mark.parametrize("K", [1, 2, 5])
def test_critic_pairs_modes(K):
    shared = np.asarray(critics.critic_pairs(ESACConfig(num_heads=K, critic_mode="shared")))
    np.testing.assert_array_equal(shared, np.tile([[0, 1]], (K, 1)))
    indep = np.asarray(critics.critic_pairs(ESACConfig(num_heads=K)))
    np.testing.assert_array_equal(indep, np.asarray(critics.circular_pairs(K)))


# ----------------------------------------------------------------------------- 2. REDQ target
def test_redq_target_matches_numpy():
    r = rng(2)
    C, B = 5, 9
    q_next = r.normal(size=(C, B)) * 3.0
    reward = r.normal(size=B)
    terminal = (r.random(B) < 0.4).astype(np.float64)
    terminal[:2] = [1.0, 0.0]
    subset = np.array([3, 1])
    got = losses.redq_target(f32(q_next), jnp.asarray(subset), f32(reward), f32(terminal), 0.2,
                             0.99)
    want = 0.2 * reward + 0.99 * (1.0 - terminal) * np.minimum(q_next[3], q_next[1])
    np.testing.assert_allclose(np.asarray(got), want, rtol=RTOL, atol=ATOL)
    # terminal rows carry no bootstrap at all
    np.testing.assert_allclose(np.asarray(got)[terminal == 1], 0.2 * reward[terminal == 1],
                               rtol=RTOL)
    # the reading of how far that min sits below the critics' mean
    gap = losses.target_pessimism(f32(q_next), jnp.asarray(subset), f32(terminal), 0.99)
    want_gap = np.mean(0.99 * (1.0 - terminal) * (q_next.mean(0) - np.minimum(q_next[3],
                                                                                q_next[1])))
    np.testing.assert_allclose(float(gap), want_gap, rtol=RTOL, atol=ATOL)


def test_redq_subset_of_every_critic_draws_nothing():
    # a proper subset is a random draw of distinct critics; one of every critic is all of them,
    # in order (no sort on the GPU), and its min is the min of any permutation of them
    picks = {tuple(sorted(np.asarray(losses.redq_subset(jax.random.PRNGKey(i), 5, 2))))
             for i in range(20)}
    assert len(picks) > 3 and all(len(set(p)) == 2 for p in picks)
    for n in (1, 2, 4):
        for size in (n, n + 1):
            np.testing.assert_array_equal(np.asarray(losses.redq_subset(
                jax.random.PRNGKey(0), n, size)), np.arange(n))
    q = f32(rng(3).normal(size=(2, 7)))
    shuffled = jax.random.permutation(jax.random.PRNGKey(1), 2)
    np.testing.assert_array_equal(np.asarray(jnp.min(q[losses.redq_subset(None, 2, 2)], 0)),
                                  np.asarray(jnp.min(q[shuffled], 0)))
    text = jax.jit(lambda k: losses.redq_subset(k, 2, 2)).lower(jax.random.PRNGKey(0)).as_text()
    assert "sort" not in text


# ----------------------------------------------------------------------------- 3. weights
def test_importance_weights_matches_numpy():
    r = rng(3)
    q = r.normal(size=(2, 3, 7))
    for alpha, c in [(0.7, 5.0), (2.5, 1.3)]:
        got = losses.importance_weights(f32(q), jnp.float32(alpha), c)
        np.testing.assert_allclose(np.asarray(got), np_softmax(c * q / alpha), rtol=RTOL, atol=1e-7)


def test_importance_weights_stable_for_large_q():
    # Integer q and alpha = 0.5 make c q / alpha exact in float32, so the reference is exact too;
    # exp(c q / alpha) itself would overflow (logits ~ 1e4 .. 1e6).
    r = rng(33)
    q = r.integers(1_000, 100_000, size=(4, 6)).astype(np.float64)
    q[:, 1] = q[:, 0] - 1.0  # close runner-up so weights are not all one-hot
    got = np.asarray(losses.importance_weights(f32(q), jnp.float32(0.5), 5.0))
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, np_softmax(5.0 * q / 0.5), rtol=RTOL, atol=1e-7)
    np.testing.assert_allclose(got.sum(-1), 1.0, rtol=RTOL)


# ----------------------------------------------------------------------------- 4. pair-min Q
@pytest.mark.parametrize("pairs", [[[0, 1], [1, 2], [2, 3], [3, 0]], [[2, 0], [3, 3], [1, 2]]])
def test_pair_min_q_real_critic(pairs):
    obs, d = 3, 2
    net, params = critic_setup(4, obs, d)
    pairs = np.asarray(pairs)
    K = len(pairs)
    r = rng(4)
    s = r.normal(size=(K, 5, obs))
    a = r.uniform(-1, 1, size=(K, 5, d))
    got = np.asarray(critics.pair_min_q(net, params, jnp.asarray(pairs, jnp.int32), f32(s), f32(a)))
    want = np.stack([np.minimum(np_critic(params, i, s[k], a[k]), np_critic(params, j, s[k], a[k]))
                     for k, (i, j) in enumerate(pairs)])
    assert got.shape == (K, 5)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    # the two critics of a pair really differ, so the min is not trivially one of them everywhere
    assert not np.allclose(np_critic(params, 0, s[0], a[0]), np_critic(params, 1, s[0], a[0]))


# ----------------------------------------------------------------------------- 7. disagreement
def test_trajectory_disagreement():
    preds = rng(10).normal(size=(5, 4, 3, 2, 6))
    got = np.asarray(exploration.trajectory_disagreement(f32(preds)))
    delta = preds.std(axis=0, ddof=1).mean(axis=-1)          # (P, 3, 2)
    want = np.sqrt((delta**2).mean(axis=0))
    assert got.shape == (3, 2)
    np.testing.assert_allclose(got, want, rtol=RTOL)


# ----------------------------------------------------------------------------- 8. windowed Pearson
def test_tide_ring_empty_rho_is_zero():
    assert float(exploration.TideRing.create(16).rho()) == 0.0


def test_tide_ring_windowed_pearson_wraps():
    W, E, K, N = 5, 2, 3, 4
    r = rng(11)
    ring = exploration.TideRing.create(W)
    xs, ys = [], []
    for step in range(7):  # 14 decisions through a 5-slot ring: wraps twice, W not a multiple of E
        x = r.normal(size=(E, K, N)) + 0.5
        y = 0.6 * x + r.normal(size=(E, K, N)) * (0.5 + 0.2 * step)
        ring = ring.push(exploration.decision_stats(f32(x), f32(y)))
        xs.extend(x)
        ys.extend(y)
        last = slice(max(0, len(xs) - W), len(xs))
        want = np.corrcoef(np.ravel(xs[last]), np.ravel(ys[last]))[0, 1]
        np.testing.assert_allclose(float(ring.rho()), want, rtol=1e-4, atol=1e-5)


def test_tide_ring_push_more_rows_than_window():
    W = 3
    r = rng(12)
    x = r.normal(size=(5, 2, 4))
    y = x - r.normal(size=(5, 2, 4))
    ring = exploration.TideRing.create(W).push(exploration.decision_stats(f32(x), f32(y)))
    want = np.corrcoef(x[-W:].ravel(), y[-W:].ravel())[0, 1]
    np.testing.assert_allclose(float(ring.rho()), want, rtol=1e-4, atol=1e-5)


# ----------------------------------------------------------------------------- 9. temperature
def test_noise_entropy_and_alpha_loss():
    d = 6
    for log_alpha in [math.log(5.0), -0.3, 0.0]:
        alpha = math.exp(log_alpha)
        H = float(losses.noise_entropy(jnp.float32(log_alpha), d, 0.1))
        H_ref = d / 2 * math.log(2 * math.pi * math.e * (0.1 * alpha) ** 2)
        np.testing.assert_allclose(H, H_ref, rtol=RTOL, atol=1e-5)
        target = -0.9 * d

        def loss(la):
            return losses.alpha_loss(la, losses.noise_entropy(la, d, 0.1), target)

        np.testing.assert_allclose(float(loss(jnp.float32(log_alpha))),
                                   -log_alpha * (target - H_ref), rtol=RTOL, atol=1e-5)
        # H is held constant: d/dlog_alpha = -(target - H), not -(target - H) + log_alpha * d
        g = float(jax.grad(loss)(jnp.float32(log_alpha)))
        np.testing.assert_allclose(g, -(target - H_ref), rtol=RTOL, atol=1e-5)


def test_alpha_equilibrium():
    d = 4
    # H(alpha) = -0.9 d  <=>  log(2 pi e) + 2 log(0.1 alpha) = -1.8
    alpha_eq = 10.0 * math.exp((-1.8 - math.log(2 * math.pi * math.e)) / 2)
    np.testing.assert_allclose(alpha_eq, 0.98, atol=0.01)
    H = float(losses.noise_entropy(jnp.float32(math.log(alpha_eq)), d, 0.1))
    np.testing.assert_allclose(H, -0.9 * d, atol=1e-5)
    g = jax.grad(lambda la: losses.alpha_loss(la, losses.noise_entropy(la, d, 0.1), -0.9 * d))
    assert abs(float(g(jnp.float32(math.log(alpha_eq))))) < 1e-4
    assert float(g(jnp.float32(math.log(5.0)))) > 0  # alpha too big -> gradient descent lowers it
    assert float(g(jnp.float32(math.log(0.2)))) < 0


# --------------------------------------------------------------------- 10. policy loss depends on Q
POLICY_OBS, POLICY_D = 3, 2


def policy_loss_setup(backbone: str, candidates: str):
    from esac_mjx.backbones import make_generative
    cfg = ESACConfig(num_heads=2, hidden=(16, 16), critic_hidden=(16, 16), denoise_steps=4,
                     num_mc=8, num_particles=4, bootstrap="none", backbone=backbone,
                     policy_candidates=candidates)
    gen = make_generative(cfg)
    pnet = networks.make_policy_net(cfg, POLICY_D)
    cnet = networks.make_critic_net(cfg)
    pparams = init_stacked(pnet, 1, cfg.num_heads, jnp.zeros((1, POLICY_D)), jnp.zeros((1,)),
                           jnp.zeros((1, POLICY_OBS)))
    s = f32(rng(13).normal(size=(6, POLICY_OBS)))

    @jax.jit
    def value_and_grad(policy_params, critic_params):
        def f(p):
            return losses.generative_policy_loss(p, cfg=cfg, gen=gen, policy_net=pnet,
                                                 critic_net=cnet, critic_params=critic_params, s=s,
                                                 alpha=jnp.float32(0.5),
                                                 key=jax.random.PRNGKey(3))[0]
        return jax.value_and_grad(f)(policy_params)

    def grad_and_loss(critic_params):  # one compilation per (backbone, candidates)
        loss, g = value_and_grad(pparams, critic_params)
        return float(loss), g

    def critics(seed):
        return init_stacked(cnet, seed, cfg.num_critics, jnp.zeros((1, POLICY_OBS)),
                            jnp.zeros((1, POLICY_D)))
    return grad_and_loss, critics


def scale_critic_output(critic_params, factor: float):
    """Q -> factor * Q: scale the last Dense layer (argmax over candidates is unchanged)."""
    layers = critic_params["params"]["MLP_0"]
    last = max(layers, key=lambda n: int(n.split("_")[1]))
    new = dict(layers)
    new[last] = {k: v * factor for k, v in layers[last].items()}
    return {"params": {**critic_params["params"], "MLP_0": new}}


@pytest.mark.parametrize("backbone", ["flow", "diffusion"])
@pytest.mark.parametrize("candidates", ["policy", "reverse"])
def test_policy_gradient_depends_on_critic(backbone, candidates):
    grad_and_loss, critics = policy_loss_setup(backbone, candidates)
    qa, qb = critics(10), critics(20)
    loss_a, g_a = grad_and_loss(qa)
    loss_a2, g_a2 = grad_and_loss(qa)
    _, g_b = grad_and_loss(qb)
    assert np.isfinite(loss_a)
    assert tree_rel_diff(g_a, g_a2) < 1e-6          # deterministic given key and inputs
    assert tree_rel_diff(g_a, g_b) > 1e-3           # ... and the critic matters
    # Positive scaling of Q keeps every argmax (reverse mode's best-of-N) and only sharpens the
    # weights softmax(c q / alpha): the loss/gradient must still move.
    loss_s, g_s = grad_and_loss(scale_critic_output(qa, 30.0))
    assert tree_rel_diff(g_a, g_s) > 1e-3
    assert abs(loss_s - loss_a) > 1e-4 * abs(loss_a)


# ----------------------------------------------------------------------------- 11. bootstrap mask
def test_bootstrap_mask_modes():
    key = jax.random.PRNGKey(11)
    K, B, p = 3, 20, 0.8
    np.testing.assert_array_equal(np.asarray(losses.bootstrap_mask(key, "none", p, K, B)),
                                  np.ones((K, B)))
    scal = np.asarray(losses.bootstrap_mask(key, "scalar", p, K, B))
    bern = np64(jax.random.bernoulli(key, p, (K, B)))
    assert scal.shape == (K, B)
    np.testing.assert_allclose(scal, np.broadcast_to(bern.mean(1, keepdims=True), (K, B)),
                               rtol=RTOL)
    np.testing.assert_allclose(scal * B, np.round(scal * B), atol=1e-4)  # a mean of B bits
    big = np.asarray(losses.bootstrap_mask(jax.random.PRNGKey(12), "per_sample", p, 4, 20000))
    assert set(np.unique(big)) <= {0.0, 1.0}
    assert abs(big.mean() - p) < 0.01
    assert np.all(np.abs(big.mean(1) - p) < 0.02)


# ----------------------------------------------------------------------------- 12. tanh Gaussian
def test_gaussian_tanh_logprob():
    r = rng(12)
    mean = r.uniform(-0.8, 0.8, size=(7, 3))
    log_std = r.uniform(-1.0, -0.2, size=(7, 3))
    a, logp = gaussian.sample(f32(mean), f32(log_std), jax.random.PRNGKey(12))
    a = np64(a)
    assert np.all(np.abs(a) < 1)
    u = np.arctanh(a)
    z = (u - mean) / np.exp(log_std)
    want = np.sum(-0.5 * z**2 - 0.5 * np.log(2 * np.pi) - log_std - np.log(1 - a**2), axis=-1)
    assert logp.shape == (7,)
    np.testing.assert_allclose(np.asarray(logp), want, rtol=1e-4, atol=1e-4)


# ----------------------------------------------------------------------------- 13. replay ring
def transition(t: int, obs_dim: int, d: int):
    """Transition number t, with every field a distinct function of t."""
    return (t + 0.1 * np.arange(obs_dim), -t - 0.01 * np.arange(d), 100.0 + t,
            1000.0 + t + 0.1 * np.arange(obs_dim), float(t % 2), float(t % 3 == 0))


def test_replay_ring_wraps_and_samples_filled_rows():
    cap, E, obs_dim, d = 7, 3, 2, 2
    buf = replay.create(cap, obs_dim, d)
    written = 0
    for _ in range(5):  # 15 transitions through 7 slots
        rows = [transition(written + i, obs_dim, d) for i in range(E)]
        cols = [f32(np.stack([np.asarray(r[j]) for r in rows])) for j in range(6)]
        buf = replay.insert(buf, *cols)
        written += E
        assert int(buf.size) == min(written, cap)
        assert int(buf.ptr) == written % cap
        for slot in range(cap):
            ts = [t for t in range(written) if t % cap == slot]
            if not ts:
                np.testing.assert_array_equal(np.asarray(buf.obs[slot]), 0.0)
                continue
            o, a, rew, no, term, trunc = transition(ts[-1], obs_dim, d)
            np.testing.assert_allclose(np.asarray(buf.obs[slot]), o, rtol=1e-6)
            np.testing.assert_allclose(np.asarray(buf.action[slot]), a, rtol=1e-6)
            assert float(buf.reward[slot]) == rew
            np.testing.assert_allclose(np.asarray(buf.next_obs[slot]), no, rtol=1e-6)
            assert float(buf.terminal[slot]) == term and float(buf.truncation[slot]) == trunc
        # sampling draws only filled rows, each a whole transition
        batch = replay.sample(buf, jax.random.PRNGKey(written), 64)
        valid = {ts for ts in range(max(0, written - cap), written)}
        t_of_row = np.asarray(batch.reward) - 100.0
        assert set(np.round(t_of_row).astype(int)) <= valid
        if written < cap:
            assert len(set(np.round(t_of_row).astype(int))) == written  # every filled row reachable
        for i, t in enumerate(np.round(t_of_row).astype(int)):
            o, a, _, no, term, _ = transition(int(t), obs_dim, d)
            np.testing.assert_allclose(np.asarray(batch.obs[i]), o, rtol=1e-6)
            np.testing.assert_allclose(np.asarray(batch.action[i]), a, rtol=1e-6)
            np.testing.assert_allclose(np.asarray(batch.next_obs[i]), no, rtol=1e-6)
            assert float(batch.terminal[i]) == term


def test_polyak_matches_float64_and_keeps_equal_leaves_exact():
    from esac_mjx.actors import polyak
    r = np.random.default_rng(5)
    t = {"w": r.normal(size=(3, 4)).astype(np.float32),
         "prior": r.normal(size=7).astype(np.float32)}
    o = {"w": r.normal(size=(3, 4)).astype(np.float32), "prior": t["prior"].copy()}
    for tau in (0.005, 0.3, 1.0):
        got = polyak(jax.tree_util.tree_map(jnp.asarray, t), o, tau)
        want = (1 - tau) * t["w"].astype(np.float64) + tau * o["w"].astype(np.float64)
        np.testing.assert_allclose(got["w"], want, rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(got["prior"], t["prior"])  # a fixed prior stays bit-exact


@pytest.mark.parametrize("candidates", ["policy", "reverse"])
def test_policy_loss_reports_the_candidates_spread_and_saturation(candidates):
    """candidate_std / candidate_saturation against float64 on the loss's own candidates, rebuilt
    from its key; a policy pushed to the bounds (last layer x 1e3) reads saturated."""
    from esac_mjx.backbones import make_generative
    cfg = ESACConfig(num_heads=2, hidden=(16, 16), critic_hidden=(16, 16), denoise_steps=4,
                     num_mc=8, num_particles=4, bootstrap="none", backbone="flow",
                     policy_candidates=candidates)
    gen = make_generative(cfg)
    pnet, cnet = networks.make_policy_net(cfg, POLICY_D), networks.make_critic_net(cfg)
    pparams = init_stacked(pnet, 1, cfg.num_heads, jnp.zeros((1, POLICY_D)), jnp.zeros((1,)),
                           jnp.zeros((1, POLICY_OBS)))
    cparams = init_stacked(cnet, 2, cfg.num_critics, jnp.zeros((1, POLICY_OBS)),
                           jnp.zeros((1, POLICY_D)))
    s, key = f32(rng(14).normal(size=(6, POLICY_OBS))), jax.random.PRNGKey(3)

    @jax.jit  # one compile for both readings, where eager runs a hundred small ones
    def aux_of(p):
        return losses.generative_policy_loss(p, cfg=cfg, gen=gen, policy_net=pnet, critic_net=cnet,
                                             critic_params=cparams, s=s, alpha=jnp.float32(0.5),
                                             key=key)[1]

    def readings(p):
        aux = aux_of(p)
        return float(aux["candidate_std"]), float(aux["candidate_saturation"])

    std, sat = readings(pparams)
    if candidates == "policy":
        k_cand = jax.random.split(key, 5)[0]
        cands = np64(jax.jit(lambda p: losses.sample_heads(gen, pnet, p, s[:, None], k_cand,
                                                           (6, cfg.num_mc, POLICY_D))[0])(pparams))
        assert std == pytest.approx(cands.std(axis=-2).mean(), rel=1e-5)
        assert sat == pytest.approx(np.mean(np.abs(cands) > 0.99), abs=1e-7)
    assert 0 < std and 0 <= sat < 1
    _, sat_big = readings(scale_critic_output(pparams, 1e3))  # any stacked MLP's last layer
    assert sat_big > max(0.5, sat)

