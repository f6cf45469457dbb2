"""Whole-state checkpoints: exact resume, refusal of other configs, fallback past a corrupt latest
checkpoint, load_policy, the NaN guard and the memory check."""
from __future__ import annotations

import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Wrapper
from conftest import TINY, TINY_SIZES

import esac_mjx
from esac_mjx import checkpoint, envs, presets
from esac_mjx.train import seed_keys
from esac_mjx.validation import check_memory

CFG = presets.get("quick", **TINY)
ARGS = dict(num_envs=TINY_SIZES["num_envs"], episode_length=TINY_SIZES["episode_length"],
            num_evals=2, num_eval_envs=TINY_SIZES["num_eval_envs"], num_seeds=2)
STEPS = TINY_SIZES["num_timesteps"]


class Stop(Exception):
    pass


def _train(**kw):
    return esac_mjx.train("point_mass_jax", STEPS, config=kw.pop("config", CFG),
                          native_metrics=True, **{**ARGS, **kw})


def _leaves(t):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(t)]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("full")
    _, params, m = _train(checkpoint_logdir=str(d))
    return d, params, m


def test_resume_is_bit_identical(full_run, tmp_path):
    _, params, m = full_run

    def stop_after_first(step, metrics):
        raise Stop()

    with pytest.raises(Stop):
        _train(checkpoint_logdir=str(tmp_path), progress_fn=stop_after_first)
    assert sorted(os.listdir(tmp_path)) == ["1"]
    _, params2, m2 = _train(checkpoint_logdir=str(tmp_path), restore_checkpoint_path=str(tmp_path))
    for a, b in zip(_leaves(params), _leaves(params2)):
        np.testing.assert_array_equal(a, b)
    for k in ("critic_loss", "policy_loss", "eval_return_mean", "alpha"):
        np.testing.assert_array_equal(m[k], m2[k])


def test_other_config_is_refused_by_name(full_run):
    d, _, _ = full_run
    with pytest.raises(ValueError, match=r"config.gamma: checkpoint 0.99 vs now 0.9"):
        _train(config=CFG.replace(gamma=0.9), restore_checkpoint_path=str(d))
    with pytest.raises(ValueError, match="num_seeds: checkpoint 2 vs now 1"):
        _train(num_seeds=1, restore_checkpoint_path=str(d))


def test_execution_only_fields_may_change_on_resume():
    import dataclasses

    from esac_mjx.checkpoint import _mismatch
    now = {"config": dataclasses.asdict(CFG.replace(chain_unroll=4)), "env": "point_mass_jax"}
    old = {"config": {k: v for k, v in now["config"].items() if k != "chain_unroll"},
           "env": "point_mass_jax"}
    old["config"]["fused_sampling"] = not now["config"]["fused_sampling"]
    assert _mismatch(old, now) == []  # a checkpoint from before the field, other kernel path
    old["config"]["gamma"] = 0.5
    assert _mismatch(old, now) == [f"config.gamma: checkpoint 0.5 vs now {CFG.gamma!r}"]
    # a checkpoint from before a training field: it ran at the field's default
    old = {"config": {k: v for k, v in now["config"].items() if k != "normalize_observations"},
           "env": "point_mass_jax"}
    assert _mismatch(old, now) == []
    now["config"]["normalize_observations"] = True
    assert _mismatch(old, now) == ["config.normalize_observations: checkpoint False vs now True"]


def _like_and_meta(tr):
    like = tr.init(seed_keys(0, 2))
    meta = checkpoint.run_meta(CFG, "point_mass_jax", 2, 10, 2, 0, STEPS, tr.obs_dim, tr.action_dim)
    return like, meta


def test_corrupt_latest_is_moved_aside(full_run, tmp_path, capsys, tiny_trainer):
    d, _, _ = full_run
    shutil.copytree(d, tmp_path / "c")
    state_dir = tmp_path / "c" / "2" / "state"
    for root, _, files in os.walk(state_dir):
        for f in files:
            with open(os.path.join(root, f), "wb") as fh:
                fh.write(b"garbage")
    like, meta = _like_and_meta(tiny_trainer)
    _, step = checkpoint.restore(str(tmp_path / "c"), like, meta)
    out = capsys.readouterr()
    assert step == 1 and out.out.count("\n") == 1 and "moved it aside" in out.out, out
    assert sorted(os.listdir(tmp_path / "c")) == ["1", "corrupt-2"] and out.err == ""


def _save_packed(path, step, packed, meta):
    import orbax.checkpoint as ocp
    m = checkpoint.manager(str(path))
    m.mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(packed),
                                             meta=ocp.args.JsonSave({**meta, "with_replay": True})))
    m.close()


def test_leaves_keyed_by_name_and_older_layouts(full_run, tmp_path, monkeypatch,
                                                 tiny_trainer):
    d, _, _ = full_run
    import orbax.checkpoint as ocp
    from etils import epath
    saved = ocp.StandardCheckpointHandler().metadata(epath.Path(str(d / "2" / "state"))).tree
    assert ".seeds.agent.log_alpha" in saved and ".env_steps" in saved and not any(
        k.isdigit() for k in saved)
    like, meta = _like_and_meta(tiny_trainer)
    state, _ = checkpoint.restore(str(d), like, meta)
    named = checkpoint._named_leaves(state)
    # The layout before names (keys by flat index) still loads, to the same state.
    _save_packed(tmp_path / "old", 2, checkpoint._legacy_leaves(state), meta)
    old, step = checkpoint.restore(str(tmp_path / "old"), like, meta)
    assert step == 2
    for a, b in zip(_leaves(old), _leaves(state)):
        np.testing.assert_array_equal(a, b)
    # A checkpoint without a leaf the state has now (one saved before that leaf existed).
    without_key = {k: v for k, v in named.items() if k != ".seeds.key"}
    _save_packed(tmp_path / "missing", 1, without_key, meta)
    with pytest.raises(ValueError, match=r"checkpoint 1 lacks state leaves .*: \.seeds\.key;"):
        checkpoint.restore(str(tmp_path / "missing"), like, meta)
    assert os.path.isdir(tmp_path / "missing" / "1")  # refused, not taken for corrupt
    monkeypatch.setattr(checkpoint, "MAY_START_FRESH", (".seeds.key",))
    fresh, _ = checkpoint.restore(str(tmp_path / "missing"), like, meta)
    np.testing.assert_array_equal(fresh.seeds.key, like.seeds.key)
    np.testing.assert_array_equal(fresh.seeds.agent.log_alpha, state.seeds.agent.log_alpha)
    monkeypatch.setattr(checkpoint, "MAY_START_FRESH", ())
    # Index-keyed, from a state with one leaf fewer: every index after it would shift.
    shifted = checkpoint._legacy_leaves(state)
    del shifted[min(shifted)]
    shifted = {f"{i:05d}": v for i, v in enumerate(shifted.values())}
    _save_packed(tmp_path / "shifted", 1, shifted, meta)
    with pytest.raises(ValueError, match="keys its leaves by position"):
        checkpoint.restore(str(tmp_path / "shifted"), like, meta)


def test_load_policy_matches_make_policy(full_run, tiny_trainer):
    d, params, _ = full_run
    policy = checkpoint.load_policy(str(d), seed_index=1)
    obs = jax.random.normal(jax.random.PRNGKey(0), (3, 4))
    a = np.asarray(policy(obs, jax.random.PRNGKey(1)))
    assert a.shape == (3, 2) and np.all(np.abs(a) <= 1)
    p1 = jax.tree_util.tree_map(lambda x: x[1], params)
    p0 = jax.tree_util.tree_map(lambda x: x[0], params)
    tr = tiny_trainer
    want = tr.agent.deterministic_action(p1["policy"], p1["critic"], obs, jax.random.PRNGKey(1))
    np.testing.assert_allclose(a, np.asarray(want), rtol=1e-5, atol=1e-6)
    other = tr.agent.deterministic_action(p0["policy"], p0["critic"], obs, jax.random.PRNGKey(1))
    assert not np.allclose(a, np.asarray(other))


class NaNAfter(Wrapper):
    """Rewards turn NaN from the 50th step of an episode on."""

    def reset(self, rng):
        st = self.env.reset(rng)
        return st.replace(info={**st.info, "t": jnp.zeros(())})

    def step(self, state, action):
        st = self.env.step(state, action)
        t = state.info["t"] + 1
        return st.replace(reward=jnp.where(t >= 50, jnp.nan, st.reward), info={**st.info, "t": t})


def test_nan_guard_stops_and_keeps_last_good_checkpoint(tmp_path):
    env = NaNAfter(envs.make_env("point_mass_jax"))
    with pytest.raises(FloatingPointError,
                       match=r"non-finite .*critic_loss.* epoch 1 \(first at env step 1\d\d\)"):
        esac_mjx.train(env, 160, config=CFG, num_envs=2, episode_length=100, num_evals=2,
                       num_eval_envs=2, checkpoint_logdir=str(tmp_path),
                       eval_env=envs.make_env("point_mass_jax"), native_metrics=True)
    assert sorted(os.listdir(tmp_path)) == ["1"]


def test_memory_check_names_the_fix(tiny_trainer):
    tr = tiny_trainer
    with pytest.raises(MemoryError, match=r"use buffer_size <= \d+ or fewer seeds"):
        check_memory(tr, num_seeds=4, free_bytes=10_000)
    check_memory(tr, num_seeds=4, free_bytes=10**10)
