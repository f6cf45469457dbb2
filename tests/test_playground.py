"""MuJoCo Playground envs as `playground:<Name>` (the optional extra `.[playground]`).

CI installs `.[test]` only: there the tests that need the extra skip with a reason, and the
error-message tests run as they are (where the extra is installed they hide it from imports)."""
from __future__ import annotations

import importlib.util
import subprocess
import sys

import jax
import numpy as np
import pytest

import esac_mjx
from esac_mjx import brax_compat, envs, playground, presets
from esac_mjx.validation import check_train_args

TINY = dict(num_heads=2, hidden=(16, 16), critic_hidden=(16, 16), denoise_steps=4, num_particles=4,
            num_mc=4, eval_candidates=4, batch_size=16, buffer_size=1000, warmup_steps=16,
            alpha_delay=3, tide_window=16)
ARGS = dict(num_timesteps=64, num_envs=2, episode_length=20, num_seeds=1, num_evals=1,
            num_eval_envs=2)
INSTALL = r"pip install -e '\.\[playground\]'"


@pytest.fixture(autouse=True)
def _scratch_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT (a compiler warning) into the cwd


@pytest.fixture
def pg():
    return pytest.importorskip(
        "mujoco_playground", reason="the MuJoCo Playground extra is not installed "
                                    "(pip install -e '.[playground]'); CI's default path lacks it")


@pytest.fixture
def no_playground(monkeypatch):
    """Imports of mujoco_playground fail, as on a base install."""
    monkeypatch.setitem(sys.modules, "mujoco_playground", None)


def _fail(*_, **__):
    raise AssertionError("got past argument checks: the error must come before building or "
                         "compiling")


# ------------------------------------------------------------------ without the extra
def test_missing_extra_fails_clearly_before_compiling(no_playground, monkeypatch):
    assert not playground.available() and playground.names() == []
    with pytest.raises(ImportError, match=INSTALL):
        envs.make_env("playground:CartpoleBalance")
    cfg = presets.get("quick", **TINY)
    with pytest.raises(ImportError, match=INSTALL):
        check_train_args(environment="playground:CheetahRun", config=cfg, **ARGS)
    monkeypatch.setattr(envs, "make_env", _fail)
    monkeypatch.setattr(sys.modules["esac_mjx.loop"], "make_train", _fail)
    with pytest.raises(ImportError, match=INSTALL):
        esac_mjx.train("playground:CheetahRun", 64, config=cfg, num_envs=2, episode_length=20,
                       num_evals=1, num_eval_envs=2)


def test_unknown_names_still_list_what_is_allowed():
    known = list(envs.known_envs())
    assert "point_mass" in known and "playground:<Name>" in known  # the pattern, shown in --help
    with pytest.raises(ValueError, match=r"unknown environment 'nope'.*playground:<Name>"):
        check_train_args(environment="nope", config=presets.get("quick", **TINY), **ARGS)
    with pytest.raises(ValueError, match=r"unknown environment 'nope'.*playground:<Name>"):
        envs.make_env("nope")


def test_base_install_never_imports_playground():
    code = ("import sys, esac_mjx, esac_mjx.envs as e, esac_mjx.playground; e.known_envs(); "
            "e.check_name('ant'); e.make_env('point_mass'); "
            "assert 'mujoco_playground' not in sys.modules")  # (mujoco.mjx imports warp if present)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]


# ------------------------------------------------------------------ with the extra
def test_unknown_playground_name_lists_the_suite(pg):
    with pytest.raises(ValueError, match=r"unknown Playground environment playground:Nope.*"
                                         r"playground:CheetahRun"):
        check_train_args(environment="playground:Nope", config=presets.get("quick", **TINY), **ARGS)
    assert "playground:CheetahRun" in playground.names()
    envs.check_name("playground:CheetahRun")


def test_needed_download_that_fails_is_a_clear_error(pg, monkeypatch):
    from mujoco_playground._src import mjx_env

    def offline():
        raise subprocess.CalledProcessError(128, ["git", "clone"])

    monkeypatch.setattr(mjx_env, "ensure_menagerie_exists", offline)  # what an offline machine gets
    name = "playground:" + pg.registry.locomotion.ALL_ENVS[0]
    for build in (lambda: check_train_args(environment=name, config=presets.get("quick", **TINY),
                                           **ARGS),
                  lambda: envs.make_env(name)):
        with pytest.raises(RuntimeError, match=r"needs a download.*offline.*playground:CheetahRun"):
            build()


def test_dims_and_flat_observations(pg):
    cheetah = envs.make_env("playground:CheetahRun")
    assert isinstance(cheetah, playground.PlaygroundEnv)
    assert cheetah.env.mjx_model.impl.value == "jax"  # MJX, not Playground's default Warp
    assert envs.env_dims(cheetah) == (17, 6) and cheetah.observation_size == 17
    assert ((cheetah.episode_length, cheetah.action_repeat, cheetah.dt)
            == (1000, 1, pytest.approx(0.01)))
    assert cheetah.sys.mj_model.nu == 6

    base = pg.registry.load("CartpoleBalance", config_overrides={"impl": "jax"})

    class DictObs:
        action_size = base.action_size

        def reset(self, rng):
            st = base.reset(rng)
            return st.replace(obs={"state": st.obs, "privileged_state": st.obs})

    with pytest.raises(ValueError, match=r"dict observations \(keys \['privileged_state', "
                                         r"'state'\]\) and no key obs_key='nope'"):
        playground.PlaygroundEnv("Fake", DictObs(), obs_key="nope")


def test_dict_observations_impl_and_instances(pg):
    from mujoco_playground import wrapper

    base = pg.registry.load("CartpoleBalance", config_overrides={"impl": "jax"})
    def dict_obs(st):
        return st.replace(obs={"state": st.obs, "privileged_state": 2.0 * st.obs})

    class DictObs:  # observations as the locomotion envs give them
        action_size = base.action_size

        def reset(self, rng):
            return dict_obs(base.reset(rng))

        def step(self, st, a):
            assert set(st.obs) == {"state", "privileged_state"}  # gets its own dict back
            return dict_obs(base.step(st.replace(obs=st.obs["state"]), a))

    key, act = jax.random.PRNGKey(2), np.full((1,), 0.5, np.float32)
    want0 = base.reset(key)
    want1 = base.step(want0, act)
    for obs_key, scale in ((None, 1.0), ("privileged_state", 2.0)):
        env = playground.PlaygroundEnv("Fake", DictObs(), obs_key=obs_key)
        assert envs.env_dims(env) == (5, 1) and env.obs_key == (obs_key or "state")
        st0 = env.reset(key)
        st1 = jax.jit(env.step)(st0, act)
        np.testing.assert_allclose(np.asarray(st0.obs), scale * np.asarray(want0.obs), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(st1.obs), scale * np.asarray(want1.obs), rtol=1e-5,
                                   atol=1e-6)
    with pytest.raises(ValueError, match=r"obs_key='state' given, but .* one observation array"):
        playground.PlaygroundEnv("CartpoleBalance", base, obs_key="state")
    with pytest.raises(ValueError,
                       match=r"impl='cuda' is not allowed; choose one of \['jax', 'warp'\]"):
        playground.make("playground:CartpoleBalance", impl="cuda")
    if importlib.util.find_spec("mujoco_warp") is None:
        with pytest.raises(ImportError, match=r"impl='warp' needs MuJoCo Warp"):
            playground.make("playground:CartpoleBalance", impl="warp")
    # An instance, bare or wrapped for Brax training, is what the trainer steps (no second vmap).
    env = envs.make_env(base)
    assert isinstance(env, playground.PlaygroundEnv) and env.env is base and env.impl == "jax"
    wrapped = wrapper.wrap_for_brax_training(base, episode_length=10)
    assert brax_compat.unwrap_training(wrapped, 1) is base


def test_restarts_come_from_a_pool_of_resets(pg):
    env = playground.make("playground:CartpoleBalance", pool_size=8)
    key = jax.random.PRNGKey(3)
    # First asked for inside a trace, as in a training epoch.
    obs, rng = jax.jit(lambda k: (lambda s: (s.obs, s.info["rng"]))(env.auto_reset(k, 4)))(key)
    pool = np.asarray(env._reset_pool().obs)
    assert pool.shape == (8, 5) and len(np.unique(pool, axis=0)) == 8
    assert all(np.any(np.all(pool == o, axis=1)) for o in np.asarray(obs))
    assert len(np.unique(np.asarray(rng), axis=0)) == 4   # each restart gets its own rng stream
    fresh = jax.vmap(env.reset)(jax.random.split(key, 4))
    assert (jax.tree_util.tree_structure(env.auto_reset(key, 4))
            == jax.tree_util.tree_structure(fresh))
    # envs.step restarts finished episodes from the pool
    c = envs.reset(env, key, 4)
    c, tr, done, _ = envs.step(env, c, np.zeros((4, 1), np.float32), key, 1)
    assert np.all(np.asarray(done) == 1) and np.all(np.asarray(c.steps) == 0)
    assert all(np.any(np.all(pool == o, axis=1)) for o in np.asarray(c.state.obs))
    assert type(c.state).__name__ == "PlaygroundState"
    assert c.state.pipeline_state.q.shape == (4, 2)   # what esac-render reads


def test_trains_one_tiny_epoch(pg):
    _, params, m = esac_mjx.train("playground:CartpoleBalance", 64,
                                  config=presets.get("quick", **TINY), num_envs=2,
                                  episode_length=20, num_evals=1, num_eval_envs=2,
                                  native_metrics=True)
    assert m["nonfinite"] == [] and m["env_steps"] == 64 and m["grad_steps"] > 0
    assert np.all(np.isfinite(m["eval_return_mean"])) and np.all(np.isfinite(m["critic_loss"]))
    assert np.all(m["eval_return_mean"] > 1.0)  # Balance pays ~1 a step from upright: rewards flow
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(params))
