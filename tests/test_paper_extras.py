"""Theorem 1's variants (policy_sharing="backbone", prior_scale), the K = 1, N = 160 preset, the
per-env budgets of experiments.main_table and the gait / Q-landscape analysis maths."""
from __future__ import annotations

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from esac_mjx import networks, presets
from esac_mjx.agent import Agent, Batch
from esac_mjx.config import ESACConfig
from tests.numpy_reference import np64

TINY = dict(num_heads=3, hidden=(16, 16), critic_hidden=(16, 16), denoise_steps=4, num_particles=4,
            num_mc=4, eval_candidates=4, batch_size=8, buffer_size=64, warmup_steps=0,
            tide_window=8)
OBS, ACT = 4, 2


def _heads(x: np.ndarray) -> list[np.ndarray]:
    return [np.asarray(x[k]) for k in range(x.shape[0])]


def forward(xp, p: dict, x, t, s, time_scale: float, temb: int):
    """One head of PolicyNet written out with array module `xp` (numpy or jax.numpy), so it runs
    in float64 (the flax MLP computes in float32): Mish MLP on [s, x, emb(t)]."""
    def dense(layer, h):
        return h @ layer["kernel"] + layer["bias"]

    mish = lambda v: v * xp.tanh(xp.logaddexp(0.0, v))
    half = temb // 2
    freqs = xp.exp(-np.log(10000.0) * xp.arange(half) / max(half - 1, 1))
    ang = (t * time_scale)[..., None] * freqs
    e = xp.concatenate([xp.sin(ang), xp.cos(ang)], axis=-1)
    e = dense(p["Dense_0"], mish(dense(p["Dense_1"], e)))  # the inner Dense(2 temb) is Dense_1
    h = xp.concatenate([s, x, e], axis=-1)
    layers = sorted(p["MLP_0"], key=lambda n: int(n.split("_")[1]))
    for j, name in enumerate(layers):
        h = dense(p["MLP_0"][name], h)
        if j < len(layers) - 1:
            h = mish(h)
    return h


def np_policy(p: dict, k: int, x, t, s, time_scale: float, temb: int) -> np.ndarray:
    """Head k of a stacked PolicyNet parameter dict in float64 numpy."""
    head = jax.tree_util.tree_map(lambda v: np64(v[k]), p)
    return forward(np, head, np64(x), np64(t), np64(s), time_scale, temb)


def test_backbone_sharing_and_priors_through_real_updates():
    """One agent with both variants, several critic + policy steps on random batches: the torso
    copies stay bit-identical in the online and target policies while they train, the head layers
    and the priors differ across heads, Adam leaves the priors exactly as initialised, and each
    head's output is its trained net plus prior_scale x its prior (float64 reference)."""
    cfg = presets.get("esac_flow", **TINY, policy_sharing="backbone", prior_scale=0.7)
    agent = Agent(cfg, OBS, ACT, total_updates=20)
    assert isinstance(agent.policy_net, networks.WithPrior)
    st0 = jax.jit(agent.init)(jax.random.PRNGKey(0))  # one compile, not dozens of eager ops
    step = jax.jit(lambda st, b, k: agent.policy_step(agent.critic_step(st, b, k)[0], b, k)[0])
    r = np.random.default_rng(0)
    st = st0
    for i in range(6):
        b = Batch(jnp.asarray(r.normal(size=(8, OBS)), jnp.float32),
                  jnp.asarray(r.uniform(-1, 1, (8, ACT)), jnp.float32),
                  jnp.asarray(r.normal(size=8), jnp.float32),
                  jnp.asarray(r.normal(size=(8, OBS)), jnp.float32), jnp.zeros(8))
        st = step(st, b, jax.random.PRNGKey(i + 1))
    mask = networks.torso_mask(st.policy, len(cfg.hidden))
    flat = jax.tree_util.tree_leaves_with_path(mask)
    assert sum(m for _, m in flat) == 6  # embedding (2 layers) + hidden layer 0, kernel and bias
    for tree in (st.policy, st.policy_target):
        for (path, m), x, x0 in zip(flat, jax.tree_util.tree_leaves(tree),
                                    jax.tree_util.tree_leaves(st0.policy)):
            hs = _heads(x)
            if m:
                assert all(np.array_equal(h, hs[0]) for h in hs[1:]), path
                assert not np.array_equal(hs[0], np.asarray(x0[0])), f"{path} did not train"
            elif not (path[0].key == "prior" and path[-1].key == "bias"):  # zero-initialised
                assert not np.array_equal(hs[0], hs[1]), f"{path} is equal across heads"
    same = jax.tree_util.tree_map(np.array_equal, st.policy["prior"], st0.policy["prior"])
    assert all(jax.tree_util.tree_leaves(same)), "Adam moved the prior"
    # The target copy of the prior is Polyak-averaged with equal values: it stays bit-exact.
    same = jax.tree_util.tree_map(np.array_equal, st.policy_target["prior"], st0.policy["prior"])
    assert all(jax.tree_util.tree_leaves(same)), "Polyak moved the target's prior"
    # Parameter distance reads the trained weights only: heads equal but for their priors are at
    # distance 0, the priors (different per head by construction) do not count.
    from esac_mjx.diagnostics import param_distance, trained_params
    tied = {**st.policy, "params": jax.tree_util.tree_map(
        lambda p: jnp.broadcast_to(p[:1], p.shape), st.policy["params"])}
    assert float(param_distance(trained_params(tied))) == 0.0
    assert float(param_distance(tied)) > 0

    x = r.normal(size=(5, ACT)).astype(np.float32)
    t, s = r.uniform(size=5).astype(np.float32), r.normal(size=(5, OBS)).astype(np.float32)
    out = np.asarray(networks.apply_stacked(agent.policy_net, st.policy, x, t, s))
    net = agent.policy_net.net
    for k in range(cfg.num_heads):
        want = (np_policy(st.policy["params"], k, x, t, s, net.time_scale, net.temb_dim)
                + 0.7 * np_policy(st.policy["prior"], k, x, t, s, net.time_scale, net.temb_dim))
        np.testing.assert_allclose(out[k], want, rtol=1e-4, atol=1e-5)
    # The fused kernel's path (Pallas interpreter on CPU) adds the same prior.
    fused = networks.WithPrior(net.clone(fused=True), 0.7)
    pf = lambda n: jax.vmap(lambda p: networks.policy_forward(n, p, x, t, s))(st.policy)
    np.testing.assert_allclose(np.asarray(pf(fused)), np.asarray(pf(agent.policy_net)),
                               rtol=1e-5, atol=1e-5)


def test_tied_gradient_is_the_shared_parameter_models_gradient_float64():
    """tied_torso's torso gradient = d/d(phi) of the model whose K heads read ONE torso phi, and
    its head gradients are unchanged; checked in float64 against autodiff of the shared model and
    against central finite differences of it."""
    K = 3
    with jax.enable_x64(True):
        net = networks.PolicyNet((8, 8), ACT, "mish", 8, 20.0, "float32")
        ex = (jnp.zeros((1, ACT)), jnp.zeros((1,)), jnp.zeros((1, OBS)))
        # jitted: one compile each instead of a few hundred eager ops (8 s on 2 cores)
        p = jax.jit(lambda k: networks.init_stacked(net, k, K, *ex))(jax.random.PRNGKey(1))
        p = jax.tree_util.tree_map(lambda v: v.astype(jnp.float64), p)
        mask = networks.torso_mask(p, 2)
        p = networks.tie_heads(p, mask)
        r = np.random.default_rng(2)
        x, t = jnp.asarray(r.normal(size=(K, 6, ACT))), jnp.asarray(r.uniform(size=(K, 6)))
        s, y = jnp.asarray(r.normal(size=(K, 6, OBS))), jnp.asarray(r.normal(size=(K, 6, ACT)))
        w = jnp.asarray([0.5, 1.0, 2.0])  # heads weigh differently, as bootstrap masks make them

        def loss(stacked):
            out = jax.vmap(lambda q, *i: forward(jnp, q["params"], *i, 20.0, 8))(stacked, x, t, s)
            return jnp.sum(w * jnp.mean((out - y) ** 2, axis=(1, 2)))

        def split(tree):
            torso = jax.tree_util.tree_map(lambda v, m: v[0] if m else None, tree, mask)
            head = jax.tree_util.tree_map(lambda v, m: None if m else v, tree, mask)
            return torso, head

        def join(torso, head):  # the shared model: one torso read by every head
            return jax.tree_util.tree_map(
                lambda m, tv, hv: jnp.broadcast_to(tv, (K,) + tv.shape) if m else hv,
                mask, torso, head, is_leaf=lambda v: v is None)

        torso, head = split(p)
        grad = jax.jit(jax.grad(loss))
        g_torso, g_head = jax.jit(jax.grad(lambda a, b: loss(join(a, b)), argnums=(0, 1)))(
            torso, head)
        tie = networks.tied_torso(optax.identity(), lambda g: mask)
        tied, _ = jax.jit(lambda g: tie.update(g, tie.init(p), p))(grad(p))
        t_torso, t_head = split(tied)
        for a, b in zip(jax.tree_util.tree_leaves(t_torso), jax.tree_util.tree_leaves(g_torso)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-12)
        for a, b in zip(jax.tree_util.tree_leaves(t_head), jax.tree_util.tree_leaves(g_head)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-12)
        # Central finite differences of the shared model, in a few torso coordinates.
        flat, unravel = jax.flatten_util.ravel_pytree(torso)
        got = jax.flatten_util.ravel_pytree(t_torso)[0]
        shared = jax.jit(lambda v: loss(join(unravel(v), head)))
        for i in r.choice(flat.size, 5, replace=False):
            e = jnp.zeros_like(flat).at[i].set(1e-5)
            fd = (shared(flat + e) - shared(flat - e)) / 2e-5
            np.testing.assert_allclose(float(got[i]), float(fd), rtol=1e-6, atol=1e-9)
        # Without the tie, one head's copy sees only its own loss term: not the shared gradient.
        untied = split(grad(p))[0]
        assert not np.allclose(np.asarray(untied["params"]["Dense_0"]["kernel"]),
                               np.asarray(g_torso["params"]["Dense_0"]["kernel"]))


def test_variant_fields_reject_bad_values():
    with pytest.raises(ValueError, match=r"policy_sharing='trunk' is not allowed"):
        ESACConfig(policy_sharing="trunk").validate()
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"prior_scale=.* must be a finite number >= 0"):
            ESACConfig(prior_scale=bad).validate()
    with pytest.raises(ValueError, match=r"policy_sharing='backbone' needs >= 2 hidden layers"):
        ESACConfig(policy_sharing="backbone", hidden=(64,)).validate()
    with pytest.raises(ValueError, match=r"prior_scale=0.5 needs a generative backbone"):
        presets.get("sac", prior_scale=0.5)
    with pytest.raises(ValueError, match=r"policy_sharing='backbone' needs a generative backbone"):
        presets.get("sac", policy_sharing="backbone")
    # Off by default: the plain network and the plain optimiser.
    cfg = ESACConfig()
    assert isinstance(networks.make_policy_net(cfg, 2), networks.PolicyNet)
    tx = optax.adam(1e-3)
    assert networks.policy_optimizer(cfg, tx) is tx


def test_k1_n160_preset_and_main_table_budgets(tmp_path, monkeypatch, capsys):
    """sdac_n160 is SDAC with N = 160 (and 160 evaluation candidates), nothing else changed;
    main_table runs humanoid at 5M env steps and the others at 1M unless --num-timesteps says."""
    from experiments import main_table

    sdac, n160 = presets.get("sdac"), presets.get("sdac_n160")
    assert n160.num_heads == 1 and n160.num_particles == 160 and n160.eval_candidates == 160
    assert n160.replace(num_particles=32, eval_candidates=32) == sdac
    assert main_table.budget("humanoid") == 5_000_000 and main_table.budget("ant") == 1_000_000
    assert main_table.budget("humanoid", 64) == 64
    calls = []
    fake = lambda grid, out, **kw: calls.append((grid["envs"], kw["num_timesteps"])) or []
    monkeypatch.setattr(main_table, "run_sweep", fake)
    monkeypatch.setattr(main_table.report, "render", lambda *a, **k: "")
    out = str(tmp_path / "t.jsonl")
    assert main_table.main(["--envs", "ant,humanoid,hopper", "--out", out]) == 0
    assert calls == [(["ant", "hopper"], 1_000_000), (["humanoid"], 5_000_000)]
    calls.clear()
    assert main_table.main(["--envs", "ant,humanoid", "--out", out, "--num-timesteps", "64"]) == 0
    assert calls == [(["ant", "humanoid"], 64)]
    with pytest.raises(SystemExit) as e:
        main_table.main(["--envs", "ant,no_such_env", "--out", out])
    assert e.value.code == 2 and "no_such_env" in capsys.readouterr().err and not calls[1:]


def test_collapse_variant_arms(tmp_path, capsys):
    """The collapse experiment's Theorem 1 arms are the shared critic plus each variant, and a bad
    arm config is refused before anything is written."""
    from experiments import collapse

    assert collapse.arm_config("shared_backbone") == {"critic_mode": "shared",
                                                      "policy_sharing": "backbone"}
    assert collapse.arm_config("shared_prior", 2.5) == {"critic_mode": "shared", "prior_scale": 2.5}
    out = tmp_path / "c"
    with pytest.raises(SystemExit) as e:
        collapse.main(["--modes", "shared_backbone", "--override", "hidden=16",
                       "--out-dir", str(out)])
    assert e.value.code == 2 and "needs >= 2 hidden layers" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        collapse.main(["--modes", "shared_prior", "--prior-scale", "-1", "--out-dir", str(out)])
    assert e.value.code == 2 and "prior_scale=-1.0 must be" in capsys.readouterr().err
    assert not out.exists()


def test_gait_spectrum_and_local_maxima_on_known_signals():
    """A travelling wave of known frequency and per-joint phase step comes back as that frequency
    and those lags; two separated bumps on a grid have exactly two k-NN local maxima and two
    persistent modes, at their centres, and a third, small bump counts only below its height; a
    tilted plane has many k-NN maxima on a sampled box but one mode; PCA of points on a plane
    keeps their pairwise distances."""
    from experiments import q_landscape, swimmer_gaits

    dt, T, f, step = 0.03, 1000, 40 / (1000 * 0.03), 0.6  # f on an FFT bin: 1.333 Hz
    t = np.arange(T) * dt
    r = np.random.default_rng(0)
    angles = np.stack([0.3 * np.sin(2 * np.pi * f * t - j * step) + 0.1 for j in range(5)], axis=1)
    angles += 0.01 * r.normal(size=angles.shape)
    g = swimmer_gaits.gait_analysis(angles, dt)
    assert g["gait_freq_hz"] == pytest.approx(f) and g["joint_freqs_hz"] == pytest.approx([f] * 5)
    np.testing.assert_allclose(g["phase_lags_rad"], [step] * 4, atol=0.02)  # joint j leads j + 1
    slow = np.sin(2 * np.pi * 0.5 * t)[:, None] + 0.2 * np.sin(2 * np.pi * 2.0 * t)[:, None]
    assert swimmer_gaits.action_frequency(slow, dt) == pytest.approx(0.5, abs=1 / (T * dt))

    xs = np.linspace(-1, 1, 41)
    grid = np.stack(np.meshgrid(xs, xs), axis=-1).reshape(-1, 2)
    q = (np.exp(-np.sum((grid - [-0.5, -0.5]) ** 2, 1) / 0.05)
         + 0.8 * np.exp(-np.sum((grid - [0.5, 0.6]) ** 2, 1) / 0.05))
    mx = q_landscape.knn_local_maxima(grid, q, 8)
    np.testing.assert_allclose(sorted(map(tuple, grid[mx])), [(-0.5, -0.5), (0.5, 0.6)], atol=1e-9)
    peaks, labels = q_landscape.persistent_modes(grid, q, 8, 0.1)
    np.testing.assert_allclose(grid[peaks], [(-0.5, -0.5), (0.5, 0.6)], atol=1e-9)  # highest first
    assert set(labels) == set(peaks)
    assert labels[np.argmin(np.sum((grid - 0.55) ** 2, 1))] == peaks[1]  # in the second basin
    q3 = q + 0.05 * np.exp(-np.sum((grid - [0.6, -0.6]) ** 2, 1) / 0.01)
    assert len(q_landscape.persistent_modes(grid, q3, 8, 0.1)[0]) == 2
    assert len(q_landscape.persistent_modes(grid, q3, 8, 0.01)[0]) == 3
    box = r.uniform(-1, 1, (1500, 5))
    plane = box @ np.array([1.0, -0.5, 0.3, 0.2, 0.7])
    assert len(q_landscape.knn_local_maxima(box, plane, 10)) > 3
    assert len(q_landscape.persistent_modes(box, plane, 10, 0.1 * np.ptp(plane))[0]) == 1
    basis = np.linalg.qr(r.normal(size=(5, 2)))[0]  # an orthonormal plane in 5-D
    pts = r.normal(size=(50, 2)) @ basis.T + 0.3
    z = q_landscape.pca_fit(pts)(pts)
    d = lambda x: np.linalg.norm(x[:, None] - x[None], axis=-1)
    np.testing.assert_allclose(d(z), d(pts), atol=1e-9)


def test_landscape_analysis_normalises_states_as_training_did():
    """A normalize_observations run's critics and heads saw (s - mean) / std: the Q-landscape
    script feeds them that, from the statistics saved beside the params (a dict on restore)."""
    from esac_mjx.policy import stats_of
    from experiments import q_landscape

    agent = Agent(ESACConfig(**TINY), OBS, ACT, 1)
    params = agent.policy_params(agent.init(jax.random.PRNGKey(0)))
    r = np.random.default_rng(1)
    mean, std = r.normal(size=OBS).astype(np.float32), r.uniform(0.5, 2, OBS).astype(np.float32)
    saved = {"count": np.int32(9), "mean": mean, "summed_variance": std ** 2 * 8, "std": std}
    states = (r.normal(size=(3, OBS)) * 3 + 1).astype(np.float32)
    scaled = ((states.astype(np.float64) - mean) / std).astype(np.float32)
    actions = r.uniform(-1, 1, (5, ACT)).astype(np.float32)
    stats = stats_of({"normalizer": saved})
    got = q_landscape.critic_values(agent, params["critic"], states, actions, stats)
    want = q_landscape.critic_values(agent, params["critic"], scaled, actions)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert not np.allclose(want, q_landscape.critic_values(agent, params["critic"], states,
                                                           actions), atol=1e-3)
    key = jax.random.PRNGKey(2)
    got = q_landscape.head_candidates(agent, {**params, "normalizer": saved}, states, key)
    want = q_landscape.head_candidates(agent, params, scaled, key)
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)


def test_gait_rollouts_act_per_head_on_normalised_observations():
    """head_rollouts runs each head alone through an env (here the embedded point mass, so no
    Playground is needed), on observations normalised with the run's statistics."""
    from esac_mjx import envs
    from experiments import swimmer_gaits

    env = envs.make_env("point_mass_jax")
    obs_dim, act_dim = envs.env_dims(env)
    agent = Agent(ESACConfig(**TINY), obs_dim, act_dim, 1)
    params = agent.policy_params(agent.init(jax.random.PRNGKey(0)))
    moved = {"count": np.int32(2), "mean": np.full(obs_dim, 0.7, np.float32),
             "summed_variance": np.ones(obs_dim, np.float32), "std": np.ones(obs_dim, np.float32)}
    key = jax.random.PRNGKey(1)
    plain = swimmer_gaits.head_rollouts(agent, params, env, 4, "own", key)
    assert plain["actions"].shape == (3, 4, act_dim) and np.isfinite(plain["returns"]).all()
    assert not np.allclose(plain["actions"][0], plain["actions"][1])  # heads act apart
    other = swimmer_gaits.head_rollouts(agent, {**params, "normalizer": moved}, env, 4, "own", key)
    assert not np.allclose(other["actions"], plain["actions"], atol=1e-4)
    mean = swimmer_gaits.head_rollouts(agent, params, env, 4, "mean", key)
    assert np.isfinite(mean["actions"]).all() and not np.allclose(mean["actions"], plain["actions"])
