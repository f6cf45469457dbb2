"""hoist_first_layer: the split first layer (networks.split_policy) against a float64 numpy
policy net, every no-gradient sampling chain hoisted against the plain path, and one training
epoch with the field on and off."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy_reference import init_stacked, np64, np_mish, rng
from test_chains import np_ddpm_chain

from esac_mjx import exploration as xp
from esac_mjx import losses, networks, presets
from esac_mjx.agent import Agent
from esac_mjx.backbones import make_generative, sample_heads
from esac_mjx.config import EXECUTION_ONLY, ESACConfig
from esac_mjx.types import Batch

OBS, ACT = 5, 3


# ----------------------------------------------------------------------------- float64 reference
def np_dense(p, x, i=None):
    k, b = np64(p["kernel"]), np64(p["bias"])
    if i is not None:
        k, b = k[i], b[i]
    return x @ k + b


def np_policy(net, params, x, t, s, i=None) -> np.ndarray:
    """Head i of a PolicyNet tree in float64: sinusoidal embedding of t * time_scale, its
    Dense(2e) -> Mish -> Dense(e), then the Mish MLP on concat(s, x, e) broadcast to x's rows."""
    p = params["params"]
    half = net.temb_dim // 2
    freqs = np.exp(-math.log(10000.0) * np.arange(half) / max(half - 1, 1))
    ang = (np64(t) * net.time_scale)[..., None] * freqs
    e = np.concatenate([np.sin(ang), np.cos(ang)], axis=-1)
    e = np_dense(p["Dense_0"], np_mish(np_dense(p["Dense_1"], e, i)), i)
    lead = np.shape(x)[:-1]
    h = np.concatenate([np.broadcast_to(np64(s), lead + np.shape(s)[-1:]), np64(x),
                        np.broadcast_to(e, lead + e.shape[-1:])], axis=-1)
    layers = p["MLP_0"]
    for j in range(len(layers)):
        h = np_dense(layers[f"Dense_{j}"], h, i)
        if j < len(layers) - 1:
            h = np_mish(h)
    return h


def policy_setup(precision: str = "tf32", heads: int = 2, **kw):
    cfg = ESACConfig(hidden=(16, 16), precision=precision, **kw)
    net = networks.make_policy_net(cfg, ACT)
    params = init_stacked(net, 3, heads, jnp.zeros((1, ACT)), jnp.zeros((1,)), jnp.zeros((1, OBS)))
    return cfg, net, networks.make_policy_net(cfg.replace(hoist_first_layer=True), ACT), params


def layouts(seed: int):
    """The two ways the sampling code calls a policy: a chain step (a scalar time, one state per
    env for its N draws) and TIDE's cross-head pass ((K-1, P, E, N) rows, a time per point)."""
    r = rng(seed)
    E, N, P = 4, 3, 2
    s = r.normal(size=(E, 1, OBS))
    return [(r.normal(size=(E, N, ACT)), np.asarray(0.35), s),
            (r.normal(size=(2, P, E, N, ACT)), r.uniform(0, 1, size=(P, 1, 1)), s)]


def test_split_policy_matches_float64_reference_and_plain_path():
    """float32 / tf32 (the same on CPU): within float32 of the float64 net and of the plain path
    (only the first layer's sum is reordered). bf16 / bf16_act: the products are the same bf16
    products, so nearly every output equals the plain path's exactly, and all lie within bf16
    rounding of the float64 net. WithPrior (prior_scale) splits both of its nets."""
    for prec, prior in (("float32", 0.0), ("tf32", 0.7), ("bf16", 0.0), ("bf16_act", 0.0)):
        _, net, hnet, params = policy_setup(prec, prior_scale=prior)
        head0 = jax.tree_util.tree_map(lambda a: a[0], params)
        fwd = jax.jit(lambda p, x, t, s, n=None: networks.policy_forward(n, p, x, t, s),
                      static_argnames="n")
        for x, t, s in layouts(11):
            args = (head0, jnp.asarray(x, jnp.float32), jnp.asarray(t, jnp.float32),
                    jnp.asarray(s, jnp.float32))
            plain, hoisted = np.asarray(fwd(*args, n=net)), np.asarray(fwd(*args, n=hnet))
            want = np_policy(net.net if prior else net, {"params": params["params"]}, x, t, s, 0)
            if prior:
                want = want + prior * np_policy(net.net, {"params": params["prior"]}, x, t, s, 0)
            assert hoisted.shape == plain.shape == x.shape
            if prec in ("float32", "tf32"):
                np.testing.assert_allclose(hoisted, want, rtol=1e-5, atol=2e-6)
                np.testing.assert_allclose(hoisted, plain, rtol=1e-5, atol=1e-6)
            else:
                np.testing.assert_allclose(hoisted, want, rtol=5e-2, atol=5e-2)
                assert np.mean(hoisted == plain) >= 0.98, (prec, np.abs(hoisted - plain).max())


def _dots(jaxpr) -> list[tuple[tuple[int, ...], int]]:
    """(lhs shape, contracted size) of every dot_general in a jaxpr and its sub-jaxprs."""
    out = []
    for e in jaxpr.eqns:
        if e.primitive.name == "dot_general":
            (lc, _), _ = e.params["dimension_numbers"]
            shape = tuple(e.invars[0].aval.shape)
            out.append((shape, int(np.prod([shape[i] for i in lc]))))
        for v in e.params.values():
            for sub in v if isinstance(v, (list, tuple)) else [v]:
                if hasattr(sub, "jaxpr"):
                    out += _dots(getattr(sub.jaxpr, "jaxpr", sub.jaxpr))
                elif hasattr(sub, "eqns"):
                    out += _dots(sub)
    return out


@pytest.mark.parametrize("backbone", ["flow", "diffusion"])
def test_hoisted_chain_matches_float64_chain(backbone):
    """sample_heads with the hoist: each head's T-step chain against the same chain in numpy
    float64 on the numpy policy net (re-drawing the chain's documented PRNG splits); the plain
    path's actions within float32 of it. Its jaxpr has no first-layer matmul over concat(s, x, e)
    and computes W_s s on one row per state (E rows a head), not on its E x N rows."""
    T, E, N, K = 4, 3, 5, 2
    cfg, net, hnet, params = policy_setup(backbone=backbone, denoise_steps=T)
    gen = make_generative(cfg)
    s = rng(21).normal(size=(E, 1, OBS))
    key = jax.random.PRNGKey(5)
    run = jax.jit(lambda p, s, n=None: sample_heads(gen, n, p, s, key, (E, N, ACT)),
                  static_argnames="n")
    (a_plain, _), (a_hoist, traj) = (run(params, jnp.asarray(s, jnp.float32), n=m)
                                     for m in (net, hnet))
    for k, kk in enumerate(jax.random.split(key, K)):
        f = lambda x, t: np_policy(net, params, x, t, s, k)
        if backbone == "flow":
            x = np64(jax.random.normal(kk, (E, N, ACT)))
            for n in range(T - 1, -1, -1):
                x = x - f(x, (n + 1) / T) / T
            want = np.clip(x, -1, 1)
        else:
            k0, kz = jax.random.split(kk)
            x_T = 0.5 * np64(jax.random.normal(k0, (E, N, ACT)))
            noises = [np64(jax.random.normal(z, (E, N, ACT))) for z in jax.random.split(kz, T)]
            want, _, _ = np_ddpm_chain(T, x_T, noises, f)
        np.testing.assert_allclose(np.asarray(a_hoist[k]), want, rtol=1e-4, atol=5e-5)
        np.testing.assert_allclose(np.asarray(a_plain[k]), want, rtol=1e-4, atol=5e-5)
    # the chain's own predictions at its TIDE points are the net's on its saved inputs
    t0 = np.asarray(traj.time[0])
    for i in range(len(t0)):
        want = np_policy(net, params, np64(traj.x[0, i]), t0[i], s, 0)
        np.testing.assert_allclose(np.asarray(traj.pred[0, i]), want, rtol=1e-4, atol=1e-5)
    fan_in = OBS + ACT + cfg.time_embed_dim
    dots = {m: _dots(jax.make_jaxpr(lambda p, s: sample_heads(gen, m, p, s, key, (E, N, ACT)))(
        params, jnp.asarray(s, jnp.float32)).jaxpr) for m in (net, hnet)}
    assert any(c == fan_in for _, c in dots[net])
    assert not any(c == fan_in for _, c in dots[hnet])
    state = [shape for shape, c in dots[hnet] if c == OBS]
    assert state and all(np.prod(sh) // OBS <= K * E for sh in state), state
    assert any(c == ACT and np.prod(sh) // ACT >= E * N for sh, c in dots[hnet])


@pytest.mark.parametrize("backbone,extra", [("flow", {}), ("diffusion", {"prior_scale": 0.5})])
def test_every_sampling_chain_hoisted_equals_plain(backbone, extra):
    """Acting (TIDE: the chains and the cross-head passes), the TD target's a', the policy loss
    (its candidates by the chains, and the 'reverse' mode's best-of-N pool), evaluation: the
    hoisted agent within float32 reassociation of the plain one, same params and keys."""
    base = presets.get("quick", backbone=backbone, hidden=(16, 16), critic_hidden=(16, 16),
                       num_heads=3, denoise_steps=4, num_particles=4, num_mc=4, batch_size=6,
                       eval_candidates=3, **extra)
    r = rng(31)
    obs = jnp.asarray(r.normal(size=(6, OBS)), jnp.float32)
    batch = Batch(obs, jnp.zeros((6, ACT)), jnp.ones(6), obs[::-1], jnp.zeros(6))
    outs = []
    for hoist in (False, True):
        cfg = base.replace(hoist_first_layer=hoist)
        ag = Agent(cfg, OBS, ACT, 100)
        # init jitted: op by op it dispatches (and compiles) dozens of ops
        st, ex = jax.jit(ag.init)(jax.random.PRNGKey(1)), ag.init_explore(jax.random.PRNGKey(2), 2)
        gen, rev = ag.gen, cfg.replace(policy_candidates="reverse")

        def everything(st, ex, k):
            k = jax.random.split(k, 6)
            a, _, info = ag.act(st, ex, obs[:2], k[0])
            cands, traj = ag.actor.candidates(st.policy_target, obs[:2], k[1], 4)
            cross = xp.cross_head_predictions(ag.policy_net, st.policy_target, traj, obs[:2])
            a2, _ = ag.actor.next_action(st, batch.next_obs, k[2])
            kw = dict(gen=gen, policy_net=ag.policy_net, critic_net=ag.critic_net,
                      critic_params=st.critic, s=obs, alpha=jnp.float32(0.3))
            lp = losses.generative_policy_loss(st.policy, cfg=cfg, key=k[3], **kw)[0]
            lr = losses.generative_policy_loss(st.policy, cfg=rev, key=k[4], **kw)[0]
            ev = ag.deterministic_action(st.policy_target, st.critic, obs[:2], k[5])
            return dict(act=a, delta=info["delta_traj"], cands=cands, pred=traj.pred,
                        cross=cross, a2=a2, loss_policy=lp, loss_reverse=lr, eval=ev)

        outs.append(jax.device_get(jax.jit(everything)(st, ex, jax.random.PRNGKey(4))))
    for name in outs[0]:
        np.testing.assert_allclose(outs[1][name], outs[0][name], rtol=2e-5, atol=2e-6,
                                   err_msg=name)


def test_training_epoch_with_and_without_the_hoist(tiny_trainer):
    """One trainer epoch (warm-up, then updates: acting, a', candidates all hoisted) from the
    same seed: float32 reassociation of the first layer's sum (~1e-7 relative in each hoisted
    call) is all that differs, so every parameter and metric agrees to 1e-4 relative (Adam's
    normalised steps carry small gradient differences through unchanged, not amplified), and
    no acting argmax flips (the replay holds the same actions to the same tolerance)."""
    from conftest import TINY_SIZES

    from esac_mjx import envs
    from esac_mjx.train import make_train, seed_keys
    hoisted = make_train(tiny_trainer.cfg.replace(hoist_first_layer=True),
                         envs.make_env("point_mass_jax"), **TINY_SIZES)
    got = []
    for tr in (tiny_trainer, hoisted):
        ts, m = tr.epoch(tr.init(seed_keys(5, 1)), 20)
        got.append(jax.device_get((ts, m)))
    (ts0, m0), (ts1, m1) = got
    assert int(ts0.grad_steps) == int(ts1.grad_steps) > 2
    for a, b in zip(jax.tree_util.tree_leaves(ts0), jax.tree_util.tree_leaves(ts1)):
        np.testing.assert_allclose(np.asarray(b, np.float64), np.asarray(a, np.float64),
                                   rtol=1e-4, atol=1e-5)
    for k in m0:
        np.testing.assert_allclose(np.asarray(m1[k]), np.asarray(m0[k]), rtol=1e-4, atol=1e-5,
                                   err_msg=k)


def test_hoist_field_is_execution_only_and_checked():
    assert "hoist_first_layer" in EXECUTION_ONLY
    assert ESACConfig().hoist_first_layer is False
    with pytest.raises(ValueError, match="hoist_first_layer=True needs .*fused_sampling=True"):
        presets.get("quick", hoist_first_layer=True, fused_sampling=True, precision="bf16")
    with pytest.raises(ValueError, match="backbone='gaussian'"):
        presets.get("quick_sac", hoist_first_layer=True)
    assert networks.make_policy_net(presets.get("quick", hoist_first_layer=True), 2).hoist


@pytest.mark.parametrize("part", ["act_tide", "candidate_sampling"])
def test_hoisted_counts_match_xla_cost_analysis(part):
    """benchmarks.profile's hoisted counts (chain_cost) against XLA's own count of the hoisted
    program (chains unrolled: XLA counts a while body once; a little above 1 for the elementwise
    ops and the time-embedding MLP the count leaves out), and below the plain count by exactly
    the first layer's concat columns, less W_s s once per state and the W_e e(t) table."""
    from benchmarks import counts, profile
    from esac_mjx import envs
    cfg = presets.get("quick", chain_unroll=4, batch_size=32, num_mc=8, hoist_first_layer=True)
    env = envs.make_env("point_mass_jax")
    fn, args, counted = profile.parts(cfg, env, 3)[part]
    ca = fn.lower(*args).compile().cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    assert 1.0 <= ca["flops"] / counted <= 1.25, (part, ca["flops"], counted)
    obs, d = envs.env_dims(env)
    plain = counts.flop_counts(cfg.replace(hoist_first_layer=False), obs, d, 3)[part]
    K, T, B, M, h = cfg.num_heads, cfg.denoise_steps, cfg.batch_size, cfg.num_mc, cfg.hidden[0]
    if part == "candidate_sampling":
        saved = K * (B * M * T * 2 * (obs + cfg.time_embed_dim) * h
                     - B * 2 * obs * h - T * 2 * cfg.time_embed_dim * h)
        assert plain - counted == saved
    assert counted < plain
