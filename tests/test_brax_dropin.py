"""`esac_mjx.train` as a drop-in for `brax.training.agents.sac.train`: a Brax SAC notebook cell run
with only the import changed, the same with a Playground env and its Brax wrapper, the env
preparation (action repeat, domain randomisation, taking training wrappers apart), the metrics
translation and every refusal (each before anything is built or compiled)."""
from __future__ import annotations

import functools
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import esac_mjx
from esac_mjx import brax_compat, envs, presets

# Network sizes only (the Brax keywords of each cell set the rest); gamma is overridden below.
TINY = presets.get("quick", num_heads=2, hidden=(16, 16), critic_hidden=(16, 16), denoise_steps=4,
                   num_particles=4, num_mc=4, eval_candidates=4, buffer_size=1000,
                   warmup_steps=16, alpha_delay=3, tide_window=16, gamma=0.5)
BRAX_KEYS = ("eval/episode_reward", "eval/episode_reward_std", "eval/avg_episode_length")


@pytest.fixture(autouse=True)
def _scratch_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT (a compiler warning) into the cwd


def _fail(*_, **__):
    raise AssertionError("got past argument checks: the error must come before building anything")


def _notebook_cell(train, env, **extra):
    """A Brax SAC notebook's training cell, as written for brax.training.agents.sac.train."""
    train_fn = functools.partial(
        train, num_timesteps=128, num_evals=3, episode_length=40, num_envs=2, batch_size=16,
        grad_updates_per_step=2, learning_rate=1e-3, discounting=0.97, reward_scaling=1.0,
        normalize_observations=True, seed=1, num_eval_envs=2, config=TINY, **extra)
    x_data, y_data, seen = [], [], []

    def progress(num_steps, metrics):
        x_data.append(num_steps)
        y_data.append(metrics["eval/episode_reward"])
        seen.append(metrics)
        print(f"step {num_steps}: reward {metrics['eval/episode_reward']:.3f}")

    make_inference_fn, params, metrics = train_fn(environment=env, progress_fn=progress)
    return make_inference_fn, params, metrics, x_data, y_data, seen


def _rollout(make_inference_fn, params, env, steps):
    """The notebook's hand rollout. Slicing seed 0 out of `params` is this version's make_policy
    contract (params keep the seed axis)."""
    params = jax.tree_util.tree_map(lambda x: x[0], params)
    jit_inference_fn = jax.jit(make_inference_fn(params, deterministic=True))
    jit_reset, jit_step = jax.jit(env.reset), jax.jit(env.step)
    rng = jax.random.PRNGKey(0)
    state = jit_reset(rng)
    total, actions = 0.0, []
    for _ in range(steps):
        act_rng, rng = jax.random.split(rng)
        ctrl, _ = jit_inference_fn(state.obs, act_rng)
        state = jit_step(state, ctrl)
        total += float(state.reward)
        actions.append(np.asarray(ctrl))
    return total, np.stack(actions)


def _check_reports(seen, x_data, steps):
    assert x_data == steps
    assert set(seen[0]) == set(BRAX_KEYS) | {"eval/std_episode_length", "eval/epoch_eval_time"}
    for m in seen:
        assert all(type(v) is float for v in m.values()), {k: type(v) for k, v in m.items()}
        assert all(np.isfinite(v) for v in m.values())
    last = seen[-1]
    for k in ("training/sps", "training/walltime", "training/critic_loss", "training/policy_loss",
              "training/alpha_loss", "training/alpha", "training/q_mean", "training/tide_rho",
              "training/diag_head_cosine", "training/diag_critic_distance"):
        assert k in last, k
    assert not [k for k in last if not k.startswith(("eval/", "training/"))]


def test_brax_notebook_cell_unchanged_with_action_repeat_and_randomization(monkeypatch):
    from esac_mjx.train import Trainer
    native_evals = []  # Brax's metrics come from Brax's evaluation alone, not a second one
    monkeypatch.setattr(Trainer, "evaluate_stats", lambda *a: native_evals.append(a))
    env = envs.make_env("point_mass")
    factors = jnp.array([0.5, 1.0, 4.0])

    def randomization_fn(sys, rng):  # Brax's signature; rng: one key per env
        damping = sys.dof_damping * factors[jnp.arange(rng.shape[0]) % 3][:, None]
        in_axes = jax.tree_util.tree_map(lambda _: None, sys).tree_replace({"dof_damping": 0})
        return sys.tree_replace({"dof_damping": damping}), in_axes

    make_inference_fn, params, metrics, x_data, y_data, seen = _notebook_cell(
        esac_mjx.train, env, action_repeat=2, randomization_fn=randomization_fn)
    # Brax counts: 128 env steps = 64 actions of 2 env steps; evals at 0 and after 2 epochs.
    _check_reports(seen, x_data, [0, 64, 128])
    assert metrics == seen[-1] and native_evals == []
    # point_mass never terminates: every episode is the time limit, in Brax's (env-step) units
    assert [m["eval/avg_episode_length"] for m in seen] == [40.0] * 3
    assert seen[-1]["training/env_steps"] == 128.0 and seen[-1]["training/grad_steps"] > 0
    cfg = make_inference_fn.config  # the effective config: keywords over config=
    assert (cfg.gamma, cfg.lr, cfg.updates_per_step, cfg.batch_size) == (0.97, 1e-3, 2, 16)
    assert cfg.hidden == (16, 16) and cfg.warmup_steps == 16 and cfg.normalize_observations
    total, actions = _rollout(make_inference_fn, params, env, 20)
    assert np.isfinite(total) and actions.shape == (20, 2) and np.abs(actions).max() <= 1.0


def test_playground_notebook_cell_with_its_brax_wrapper():
    pytest.importorskip("mujoco_playground", reason="the MuJoCo Playground extra is not installed")
    from mujoco_playground import registry, wrapper

    env = registry.load("CartpoleBalance", config_overrides={"impl": "jax"})
    make_inference_fn, params, _, x_data, _, seen = _notebook_cell(
        esac_mjx.train, env, wrap_env_fn=wrapper.wrap_for_brax_training)
    _check_reports(seen, x_data, [0, 64, 128])
    assert seen[-1]["eval/episode_reward"] > 1.0   # Balance pays ~1 a step while upright
    total, actions = _rollout(make_inference_fn, params, env, 10)
    assert np.isfinite(total) and actions.shape == (10, 1)


# ------------------------------------------------------------------ env preparation
def test_training_wrappers_are_taken_apart_and_refused_where_they_cannot_be():
    from brax.envs.wrappers import training as bt

    env = envs.make_env("point_mass")
    for wrapped in (bt.wrap(env, episode_length=10, action_repeat=2),
                    bt.EvalWrapper(bt.wrap(env, episode_length=10, action_repeat=2))):
        assert brax_compat.unwrap_training(wrapped, 2) is env
    assert brax_compat.unwrap_training(env, 1) is env
    with pytest.raises(ValueError, match=r"repeats actions 2 times but action_repeat=1"):
        brax_compat.unwrap_training(bt.wrap(env, episode_length=10, action_repeat=2), 1)

    class Scaled(bt.Wrapper):  # a user's wrapper of batches, outside the vmap
        pass

    with pytest.raises(ValueError, match=r"\['Scaled'\] sit\(s\) outside its vmap layer"):
        brax_compat.unwrap_training(Scaled(bt.wrap(env, episode_length=10)), 1)
    rand = lambda sys: (sys, jax.tree_util.tree_map(lambda _: None, sys))  # noqa: E731 - bound rng
    dr = bt.wrap(env, episode_length=10, randomization_fn=rand)
    with pytest.raises(ValueError, match=r"already wrapped with domain randomisation"):
        brax_compat.unwrap_training(dr, 1)
    # an inner wrapper (per env) is kept
    inner = Scaled(env)
    assert brax_compat.unwrap_training(bt.wrap(inner, episode_length=10), 1) is inner


def test_action_repeat_and_domain_randomization_step_as_written():
    key = jax.random.PRNGKey(4)
    act = jnp.array([0.7, -0.3])
    twin = envs.make_env("point_mass_jax")  # ActionRepeat is the same for any env
    st = jax.jit(twin.reset)(key)
    rep = envs.ActionRepeat(twin, 3)
    out = jax.jit(rep.step)(st, act)
    ref, reward, step = st, 0.0, jax.jit(twin.step)
    for _ in range(3):
        ref = step(ref, act)
        reward += float(ref.reward)
    np.testing.assert_allclose(np.asarray(out.obs), np.asarray(ref.obs), rtol=1e-5, atol=1e-6)
    assert float(out.reward) == pytest.approx(reward, rel=1e-5)
    assert rep.dt == pytest.approx(3 * twin.dt)

    env = envs.make_env("point_mass")  # domain randomisation swaps MJX models

    factors = np.array([0.25, 1.0, 8.0])

    def randomization_fn(sys, rng):
        damping = sys.dof_damping * factors[np.arange(rng.shape[0])][:, None]
        in_axes = jax.tree_util.tree_map(lambda _: None, sys).tree_replace({"dof_damping": 0})
        return sys.tree_replace({"dof_damping": jnp.asarray(damping)}), in_axes

    dr = envs.DomainRandomization(env, randomization_fn, key, 3)
    assert not hasattr(dr, "auto_reset")
    keys = jax.random.split(key, 16)
    sts = jax.jit(jax.vmap(dr.reset))(keys)
    idx = np.asarray(sts.info[dr.MODEL_KEY])
    assert set(idx) == {0, 1, 2}   # 16 draws of 3 models
    nxt = jax.jit(jax.vmap(dr.step, in_axes=(0, None)))(sts, act)
    assert np.array_equal(np.asarray(nxt.info[dr.MODEL_KEY]), idx)
    manual = envs.make_env("point_mass")

    @jax.jit
    def step_with(damping, s):  # the same step on an env whose damping is set by hand
        manual.unwrapped.sys = env.sys.tree_replace({"dof_damping": damping})
        try:
            return jax.vmap(manual.step, in_axes=(0, None))(s, act)
        finally:
            manual.unwrapped.sys = env.sys

    for i in range(3):
        want = step_with(env.sys.dof_damping * factors[i], sts.replace(info={}))
        np.testing.assert_allclose(np.asarray(nxt.obs)[idx == i], np.asarray(want.obs)[idx == i],
                                   rtol=1e-5, atol=1e-6)
    assert float(np.abs(np.asarray(env.sys.dof_damping) - 1.0).max()) == 0.0  # swapped back


# ------------------------------------------------------------------ config and metrics
def test_keyword_wins_over_config_and_none_keeps_it():
    cfg = presets.get("quick", gamma=0.5, lr=1e-2, warmup_steps=7)
    eff = brax_compat.effective_config(cfg, discounting=0.9, learning_rate=None,
                                       min_replay_size=100, max_replay_size=5000)
    assert (eff.gamma, eff.lr, eff.warmup_steps, eff.buffer_size) == (0.9, 1e-2, 100, 5000)
    with pytest.raises(ValueError, match=r"gamma=1.5"):
        brax_compat.effective_config(cfg, discounting=1.5)


def test_metrics_translation():
    native = {"critic_loss": np.array([0.5, 1.5], np.float32), "alpha": np.array([2.0, 3.0]),
              "buffer_size": np.array([10, 10], np.int32), "diag_head_cosine": np.array([0.1, 0.2]),
              "epoch": 3, "env_steps": 40, "env_steps_per_s": 100.0, "wall_time_s": 9.0,
              "eval_return_mean": np.array([7.0, 8.0]), "nonfinite": [],
              "first_nonfinite_env_step": None}
    ev = {"returns": np.array([[1.0, 3.0], [2.0, 2.0]]),
          "lengths": np.array([[5.0, 7.0], [7.0, 7.0]]), "time": 0.5}
    m = brax_compat.brax_metrics(ev, native, num_seeds=2, action_repeat=2)
    np.testing.assert_allclose(m["eval/episode_reward"], [2.0, 2.0])
    np.testing.assert_allclose(m["eval/episode_reward_std"], [1.0, 0.0])
    np.testing.assert_allclose(m["eval/avg_episode_length"], [12.0, 14.0])   # x action repeat
    np.testing.assert_allclose(m["training/sps"], [200.0, 200.0])
    np.testing.assert_allclose(m["training/env_steps"], [80.0, 80.0])
    np.testing.assert_allclose(m["training/critic_loss"], [0.5, 1.5])
    np.testing.assert_allclose(m["training/walltime"], [9.0, 9.0])
    assert all(isinstance(v, np.ndarray) and v.shape == (2,) for v in m.values())
    assert not {"eval_return_mean", "training/nonfinite", "training/eval_return_mean"} & set(m)
    one = brax_compat.brax_metrics({k: v[:1] if k != "time" else v for k, v in ev.items()},
                                   {k: v[:1] if isinstance(v, np.ndarray) else v
                                    for k, v in native.items()}, num_seeds=1)
    assert all(type(v) is float for v in one.values()) and one["training/alpha"] == 2.0
    with pytest.raises(TypeError, match=r"metric 'training/note' is not numeric"):
        brax_compat.brax_metrics(ev, {"note": "x"}, num_seeds=2)


def test_esac_train_run_log_gets_the_trainer_metrics():
    from esac_mjx.runlog import RunLog

    class Log:
        native_metrics = True

        def log(self, step, metrics):
            pass

    assert RunLog.native_metrics and brax_compat.wants_native(None, Log().log)
    assert not brax_compat.wants_native(None, print) and not brax_compat.wants_native(None, None)
    assert not brax_compat.wants_native(False, Log().log) and brax_compat.wants_native(True, None)


# ------------------------------------------------------------------ refusals
def test_refusals_come_before_anything_is_built(monkeypatch):
    monkeypatch.setattr(brax_compat, "prepare_env", _fail)
    monkeypatch.setattr(sys.modules["esac_mjx.loop"], "make_train", _fail)
    run = functools.partial(esac_mjx.train, "point_mass", 64, 20, num_envs=2, num_evals=1,
                            config=TINY)
    cases = [
        (dict(network_factory=object()), ValueError, r"network_factory= has no meaning.*config="
                                                     r"ESACConfig\(backbone="),
        (dict(policy_params_fn=print), ValueError, r"policy_params_fn= .*progress_fn"),
        (dict(unroll_length=10), ValueError, r"unroll_length= is an argument of Brax's PPO"),
        (dict(num_envz=3), TypeError, r"unexpected keyword argument\(s\) \['num_envz'\].*"
                                      r"wrap_env_fn"),
        (dict(normalize_observations=1), ValueError, r"normalize_observations=1 must be True "
                                                     r"or False"),
        (dict(action_repeat=0), ValueError, r"action_repeat=0 must be an integer >= 1"),
        (dict(max_devices_per_host=0), ValueError, r"max_devices_per_host=0 must be"),
        (dict(wrap_env=False, randomization_fn=lambda s, rng: s), ValueError,
         r"randomization_fn is given but wrap_env=False"),
        (dict(discounting=2.0), ValueError, r"gamma=2.0 is a probability"),
        (dict(batch_size=0), ValueError, r"batch_size=0 must be an integer >= 1"),
    ]
    for kw, exc, pattern in cases:
        with pytest.raises(exc, match=pattern):
            run(**kw)
