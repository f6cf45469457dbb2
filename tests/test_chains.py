"""The DDPM and flow (Euler) chains of docs/algorithm.md against numpy float64 references.

As in test_math: the references re-draw the same jax.random numbers and do the arithmetic in
numpy."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy_reference import ATOL, DDPM_RTOL, RTOL, f32, np64, np_ddpm_schedule, rng, tide_ns

from esac_mjx.backbones import ChainNet, diffusion, flow
from esac_mjx.config import ESACConfig


# ----------------------------------------------------------------------------- 5. diffusion
def diffusion_gen(T: int, unroll: int = 1):
    cfg = ESACConfig(backbone="diffusion", denoise_steps=T, chain_unroll=unroll)
    return cfg, diffusion.make(cfg)


@pytest.mark.parametrize("T", [1, 4, 20])
def test_diffusion_schedule(T):
    betas, abar = diffusion.schedule(ESACConfig(backbone="diffusion", denoise_steps=T))
    wb, wa = np_ddpm_schedule(T)
    np.testing.assert_allclose(np.asarray(betas), wb, rtol=RTOL, atol=1e-8)
    np.testing.assert_allclose(np.asarray(abar), wa, rtol=RTOL, atol=1e-8)


def test_diffusion_noise_invert_target():
    T = 8
    _, gen = diffusion_gen(T)
    _, abar = np_ddpm_schedule(T)
    r = rng(5)
    a0 = r.uniform(-0.95, 0.95, size=(6, 3))
    eps = r.normal(size=(6, 3))
    n = np.array([0, 1, 3, 5, 7, 7])
    x = np.asarray(gen.noise(f32(a0), jnp.asarray(n), f32(eps)))
    want = np.sqrt(abar[n])[:, None] * a0 + np.sqrt(1 - abar[n])[:, None] * eps
    np.testing.assert_allclose(x, want, rtol=RTOL, atol=ATOL)
    back = np.asarray(gen.invert(jnp.asarray(x), jnp.asarray(n), f32(eps)))
    np.testing.assert_allclose(back, a0, atol=3e-5)
    np.testing.assert_allclose(np.asarray(gen.target(f32(a0), f32(eps))), eps, rtol=RTOL)
    t = np.asarray(gen.draw_time(jax.random.PRNGKey(0), (1000,)))
    assert t.min() == 0 and t.max() == T - 1 and np.issubdtype(t.dtype, np.integer)


def exact_noise_predictor(abar: np.ndarray, a_star: np.ndarray):
    """f(x, n, s) = the exact noise of x around a*, so the predicted x0 is a* at every step."""
    ab, a = jnp.asarray(abar, jnp.float32), jnp.asarray(a_star, jnp.float32)

    def f(x, n, s):
        ab_n = ab[jnp.asarray(n).astype(jnp.int32)]
        return (x - jnp.sqrt(ab_n) * a) / jnp.sqrt(1.0 - ab_n) + 0.0 * s.sum()
    return f


@pytest.mark.parametrize("T", [4, 8])
def test_diffusion_sample_exact_predictor_and_trajectory(T):
    cfg, gen = diffusion_gen(T)
    _, abar = np_ddpm_schedule(T)
    r = rng(50 + T)
    a_star = r.uniform(-0.9, 0.9, size=(3, 2))
    s = f32(r.normal(size=(3, 4)))
    f = exact_noise_predictor(abar, a_star)
    act, traj = gen.sample(f, s, jax.random.PRNGKey(T), (3, 2))
    np.testing.assert_allclose(np.asarray(act), a_star, rtol=DDPM_RTOL, atol=1e-4)
    ns = tide_ns(T)
    assert list(cfg.tide_points) == ns
    np.testing.assert_array_equal(np.asarray(traj.time), np.asarray(ns, np.float32))
    assert traj.x.shape == (len(ns), 3, 2) and traj.pred.shape == (len(ns), 3, 2)
    for i in range(len(ns)):
        np.testing.assert_allclose(np.asarray(traj.pred[i]),
                                   np.asarray(f(traj.x[i], traj.time[i], s)), rtol=1e-5, atol=1e-5)
    # the first call (n = T-1) sees x_T = 0.5 N(0, I) drawn from the first half of split(key)
    if T - 1 in ns:
        x_T = 0.5 * np.asarray(jax.random.normal(jax.random.split(jax.random.PRNGKey(T))[0],
                                                 (3, 2)))
        np.testing.assert_allclose(np.asarray(traj.x[ns.index(T - 1)]), x_T, rtol=RTOL, atol=ATOL)


def np_ddpm_chain(T, x_T, noises, predictor):
    """Ancestral DDPM in float64: calls n = T-1..0, x0 clipped, abar_{-1} = 1."""
    betas, abar = np_ddpm_schedule(T)
    x = x_T
    xs, preds = {}, {}
    for n in range(T - 1, -1, -1):
        eps = predictor(x, n)
        xs[n], preds[n] = x, eps
        x0 = np.clip((x - np.sqrt(1 - abar[n]) * eps) / np.sqrt(abar[n]), -1, 1)
        ab_prev = abar[n - 1] if n > 0 else 1.0
        mean = (betas[n] * np.sqrt(ab_prev) / (1 - abar[n]) * x0
                + (1 - ab_prev) * np.sqrt(1 - betas[n]) / (1 - abar[n]) * x)
        var = betas[n] * (1 - ab_prev) / (1 - abar[n])
        x = mean + np.sqrt(var) * noises[T - 1 - n]
    return np.clip(x, -1, 1), xs, preds


@pytest.mark.parametrize("T,unroll", [(1, 1), (2, 1), (3, 1), (5, 1), (5, 2), (5, 5)])
def test_diffusion_ancestral_steps_match_numpy(T, unroll):
    """A linear predictor f(x, n, s) = W x + b (n + 1) + s u; the chain's PRNG noise is re-drawn
    from the documented splits (k0 -> x_T, kz -> one key per call) and the math done in numpy.
    chain_unroll > 1 must compute the same chain."""
    cfg, gen = diffusion_gen(T, unroll)
    r = rng(60 + T)
    E, d, obs = 4, 3, 2
    W = r.normal(size=(d, d)) * 0.7
    b = r.normal(size=d) * 0.3
    u = r.normal(size=(obs, d)) * 0.5
    s = r.normal(size=(E, obs))
    key = jax.random.PRNGKey(100 + T)

    def f(x, n, ss):
        return x @ f32(W) + f32(b) * (n + 1.0) + ss @ f32(u)

    act, traj = gen.sample(f, f32(s), key, (E, d))
    k0, kz = jax.random.split(key)
    x_T = 0.5 * np64(jax.random.normal(k0, (E, d)))
    noises = [np64(jax.random.normal(k, (E, d))) for k in jax.random.split(kz, T)]
    want, xs, preds = np_ddpm_chain(T, x_T, noises, lambda x, n: x @ W + b * (n + 1) + s @ u)
    tol = dict(rtol=DDPM_RTOL, atol=5e-5)
    np.testing.assert_allclose(np.asarray(act), want, **tol)
    for i, n in enumerate(tide_ns(T)):
        assert float(traj.time[i]) == n
        np.testing.assert_allclose(np.asarray(traj.x[i]), xs[n], **tol)
        np.testing.assert_allclose(np.asarray(traj.pred[i]), preds[n], **tol)


def test_diffusion_last_step_is_deterministic():
    """T = 1: the only call is n = 0, posterior variance 0, so the action is clip(x0_hat)."""
    _, gen = diffusion_gen(1)
    _, abar = np_ddpm_schedule(1)
    r = rng(7)
    c = r.normal(size=(5, 2)) * 0.05
    f = lambda x, n, s: x * 0.0 + f32(c)
    key = jax.random.PRNGKey(7)
    act1, _ = gen.sample(f, jnp.zeros((5, 1)), key, (5, 2))
    x_T = 0.5 * np64(jax.random.normal(jax.random.split(key)[0], (5, 2)))
    want = np.clip((x_T - np.sqrt(1 - abar[0]) * c) / np.sqrt(abar[0]), -1, 1)
    np.testing.assert_allclose(np.asarray(act1), want, rtol=DDPM_RTOL, atol=5e-5)


def test_diffusion_last_step_coefficient_is_one():
    """Analytically beta_0 sqrt(abar_{-1}) / (1 - abar_0) = 1 since abar_0 = 1 - beta_0."""
    _, gen = diffusion_gen(1)
    x0 = rng(71).uniform(-0.9, 0.9, size=(8, 2))
    _, abar = np_ddpm_schedule(1)
    # predictor whose x0_hat is exactly x0 for whatever x it is fed
    f = lambda x, n, s: (x - np.sqrt(abar[0]) * f32(x0)) / np.sqrt(1 - abar[0])
    act, _ = gen.sample(f, jnp.zeros((8, 1)), jax.random.PRNGKey(71), (8, 2))
    np.testing.assert_allclose(np.asarray(act), x0, rtol=RTOL, atol=ATOL)


# ----------------------------------------------------------------------------- 6. flow
def flow_gen(T: int, unroll: int = 1):
    cfg = ESACConfig(backbone="flow", denoise_steps=T, chain_unroll=unroll)
    return cfg, flow.make(cfg)


def test_flow_noise_target_invert():
    _, gen = flow_gen(8)
    r = rng(8)
    a0 = r.uniform(-0.95, 0.95, size=(6, 3))
    eps = r.normal(size=(6, 3))
    t = r.uniform(0.05, 0.95, size=6)
    x = np.asarray(gen.noise(f32(a0), f32(t), f32(eps)))
    np.testing.assert_allclose(x, (1 - t)[:, None] * a0 + t[:, None] * eps, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(np.asarray(gen.target(f32(a0), f32(eps))), eps - a0,
                               rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(np.asarray(gen.invert(jnp.asarray(x), f32(t), f32(eps))), a0,
                               atol=2e-5)
    tt = np.asarray(gen.draw_time(jax.random.PRNGKey(0), (2000,)))
    assert tt.min() > 0.0 and tt.max() <= 1.0


@pytest.mark.parametrize("T,unroll", [(4, 1), (8, 1), (8, 3), (8, 8)])
def test_flow_euler_matches_numpy(T, unroll):
    """A nonlinear velocity field v(x, t, s) = sin(x) t + (x - a*) + 0.1 s_0; x_1 = normal(key).
    chain_unroll > 1 (3: a remainder step; 8: straight-line) must compute the same chain."""
    cfg, gen = flow_gen(T, unroll)
    r = rng(80 + T)
    E, d = 5, 3
    a_star = r.uniform(-0.8, 0.8, size=(E, d))
    s = r.normal(size=(E, 2))
    key = jax.random.PRNGKey(80 + T)

    def v(x, t, ss):
        return jnp.sin(x) * t + (x - f32(a_star)) + 0.1 * ss[..., :1]

    act, traj = gen.sample(v, f32(s), key, (E, d))
    x = np64(jax.random.normal(key, (E, d)))
    xs, ts, vs = {}, {}, {}
    for n in range(T - 1, -1, -1):
        t = (n + 1) / T
        vel = np.sin(x) * t + (x - a_star) + 0.1 * s[:, :1]
        xs[n], ts[n], vs[n] = x, t, vel
        x = x - vel * (1.0 / T)
    np.testing.assert_allclose(np.asarray(act), np.clip(x, -1, 1), rtol=1e-4, atol=1e-5)
    ns = tide_ns(T)
    np.testing.assert_allclose(np.asarray(traj.time), [ts[n] for n in ns], rtol=RTOL)
    for i, n in enumerate(ns):
        np.testing.assert_allclose(np.asarray(traj.x[i]), xs[n], rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(traj.pred[i]), vs[n], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("backbone", ["flow", "diffusion"])
def test_chain_unroll_reaches_the_chain_scan(backbone):
    # (The lowered text cannot show it on CPU: threefry itself lowers to a while loop there.)
    make = flow_gen if backbone == "flow" else diffusion_gen
    f = lambda x, t, s: jnp.sin(x) * t + s
    for unroll, want in ((1, 1), (6, 6), (50, 6)):
        _, gen = make(6, unroll)
        jaxpr = jax.make_jaxpr(lambda s, k: gen.sample(f, s, k, (3, 2))[0])(jnp.ones((3, 2)),
                                                                           jax.random.PRNGKey(0))
        scans = [e for e in jaxpr.jaxpr.eqns
                 if e.primitive.name == "scan" and e.params["length"] == 6]
        assert [int(e.params["unroll"]) for e in scans] == [want], (unroll, scans)


def test_flow_exact_velocity_reaches_target():
    """v = (x_t - a*) / t is the straight-line field towards a*; Euler with it lands on a*."""
    T = 5
    _, gen = flow_gen(T)
    a_star = rng(9).uniform(-0.9, 0.9, size=(4, 2))
    v = lambda x, t, s: (x - f32(a_star)) / t
    act, _ = gen.sample(v, jnp.zeros((4, 1)), jax.random.PRNGKey(9), (4, 2))
    np.testing.assert_allclose(np.asarray(act), a_star, atol=1e-5)


@pytest.mark.parametrize("backbone", ["flow", "diffusion"])
def test_chain_run_feeds_each_step_its_table_row(backbone):
    """gen.run(ChainNet): `table` sees the T call times in call order, once, and step i gets
    row i with time i; the chain equals gen.sample of the same velocity written with its time
    (the table built from t^2 and cos t, rows a pytree)."""
    T = 5
    _, gen = (flow_gen if backbone == "flow" else diffusion_gen)(T)
    s = f32(rng(91).normal(size=(4, 2)))
    seen = []

    def table(times):
        seen.append(times)
        return {"sq": times**2, "cos": jnp.cos(times)[:, None] * jnp.ones((T, 2))}

    def predict(x, t, row):
        return 0.3 * x * row["sq"] + row["cos"] * 0.1 + s - 0.05 * t

    f = lambda x, t, ss: 0.3 * x * t**2 + jnp.cos(t) * 0.1 + ss - 0.05 * t
    key = jax.random.PRNGKey(92)
    act, traj = gen.run(ChainNet(table, predict), key, (4, 2))
    want, wtraj = gen.sample(f, s, key, (4, 2))
    assert len(seen) == 1
    ns = np.arange(T - 1, -1, -1)
    np.testing.assert_allclose(np.asarray(seen[0]), (ns + 1) / T if backbone == "flow" else ns,
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(act), np.asarray(want), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(traj.pred), np.asarray(wtraj.pred), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(traj.time), np.asarray(wtraj.time))
