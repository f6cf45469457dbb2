"""lagged_updates (the updates read the replay as it was before the iteration's env step) and
update_stream (those updates as one call on another GPU stream)."""
from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest
from conftest import TINY, TINY_SIZES, abstract_state

from esac_mjx import envs, presets
from esac_mjx.streams import STREAM_FLAG
from esac_mjx.train import make_train, seed_keys
from esac_mjx.validation import check_backend

LAGGED = dict(TINY, lagged_updates=True)


def leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def trainer_of(**over):
    return make_train(presets.get("quick", **over), envs.make_env("point_mass_jax"), **TINY_SIZES)


def steps(trainer, ts, n):
    for _ in range(n):
        ts, _ = trainer.epoch(ts, 1)
    return ts


def perturbed(ts):
    """The same state with every env's current observation moved: the next env step (its action,
    its transition) changes, nothing before it does."""
    st = ts.seeds.env.state
    env = ts.seeds.env._replace(state=st.replace(obs=st.obs + 0.5))
    return ts.replace(seeds=ts.seeds.replace(env=env))


@pytest.fixture(scope="module")
def lagged():
    return trainer_of(**LAGGED)


def test_lagged_updates_ignore_the_iterations_own_env_step(lagged, tiny_trainer):
    # At the first learning iteration (6 of warm-up's 8 env steps taken, 2 envs): the default
    # samples 16 from a replay of 8 that holds this step's 2 transitions; the lagged updates
    # sample from the 6 before it, so the agent they produce cannot depend on this env step.
    def agent_after(trainer, move):
        ts = steps(trainer, trainer.init(seed_keys(3, 2)), 3)
        assert int(ts.env_steps) == 6 and int(ts.grad_steps) == 0
        ts = steps(trainer, perturbed(ts) if move else ts, 1)
        assert int(ts.grad_steps) == 1, "the iteration to 8 env steps is the first to learn"
        return ts

    a, b = agent_after(lagged, False), agent_after(lagged, True)
    for x, y in zip(leaves(a.seeds.agent), leaves(b.seeds.agent)):
        np.testing.assert_array_equal(x, y)
    # (its transitions wait in `pending` for the next iteration's insert)
    assert not all(np.array_equal(x, y) for x, y in
                   zip(leaves(a.seeds.pending), leaves(b.seeds.pending))), "the step must differ"
    c, d = agent_after(tiny_trainer, False), agent_after(tiny_trainer, True)
    assert not all(np.array_equal(x, y) for x, y in
                   zip(leaves(c.seeds.agent), leaves(d.seeds.agent))), \
        "the default's updates sample this step's transitions: the check above could not fail"


def test_lagged_replay_holds_every_transition_once(lagged, tiny_trainer):
    # The same transitions as the default's replay, one iteration later: after n lagged
    # iterations the replay plus the pending step equal the default's replay after n (the
    # first iteration's empty pending counted nowhere); as many updates as the default's, and
    # every probe row drawn from a filled slot; the lagged epoch copies no buffer of the
    # replay's size (the insert writes in place).
    import re

    a = steps(lagged, lagged.init(seed_keys(2, 2)), 3)
    b = steps(tiny_trainer, tiny_trainer.init(seed_keys(2, 2)), 3)  # warm-up: same actions
    ra, rb = a.seeds.replay, b.seeds.replay
    assert int(ra.size[0]) == 4 and int(rb.size[0]) == 6
    np.testing.assert_array_equal(np.asarray(ra.obs)[:, :4], np.asarray(rb.obs)[:, :4])
    np.testing.assert_array_equal(np.asarray(a.seeds.pending.obs), np.asarray(rb.obs)[:, 4:6])
    a, b = steps(lagged, a, 3), steps(tiny_trainer, b, 3)
    assert int(a.grad_steps) == int(b.grad_steps) == 3
    assert lagged.probe_ready(a)
    obs = np.asarray(a.seeds.probe.obs)
    assert np.abs(obs).sum(axis=-1).min() > 0, "every probe row is drawn from the replay"
    cap = lagged.capacity  # (2 seeds: the program the steps above ran, from the cache)
    text = lagged._epoch.lower(lagged.init(seed_keys(0, 2)), 1).compile().as_text()
    assert not [ln for ln in text.splitlines()
                if re.search(rf"= f32\[2,{cap},\d+\]", ln) and " copy(" in ln]


def test_update_stream_is_the_same_function(lagged):
    streamed = trainer_of(**LAGGED, update_stream=1)
    text = streamed._epoch.lower(abstract_state(streamed, 1), 1).as_text()
    # One annotated op, the call: XLA's stream pass makes every annotated call inside it (jnp's
    # jitted helpers) a stream call of its own, and aborts on one that returns its parameter
    assert text.count("_xla_stream_annotation") == 1
    assert '_xla_stream_annotation = "1"' in text
    # the call's outputs come from a barrier (streams.on_stream says why it stays)
    assert "optimization_barrier" in text
    plain = lagged._epoch.lower(abstract_state(lagged, 1), 1).as_text()
    assert "_xla_stream_annotation" not in plain
    # The call is compiled apart from the rest (not inlined), so XLA fuses its ops in other
    # groups: the same function up to float rounding (measured here: 2.6e-10 after 3 updates).
    a = steps(lagged, lagged.init(seed_keys(1, 2)), 6)
    b = steps(streamed, streamed.init(seed_keys(1, 2)), 6)
    for x, y in zip(leaves(a), leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-8)


def test_update_stream_refusals():
    cfg = presets.get("quick", lagged_updates=True, update_stream=1)
    with pytest.raises(ValueError, match="needs lagged_updates=True"):
        dataclasses.replace(cfg, lagged_updates=False).validate()
    with pytest.raises(ValueError, match="update_stream=-1 must be an integer >= 0"):
        dataclasses.replace(cfg, update_stream=-1).validate()
    with pytest.raises(ValueError, match="xla_gpu_experimental_stream_annotation"):
        check_backend(cfg, "gpu", xla_flags="--xla_gpu_autotune_level=0")
    check_backend(cfg, "gpu", xla_flags=f"--xla_gpu_autotune_level=0 {STREAM_FLAG}")
    check_backend(cfg, "cpu", xla_flags="")  # a CPU has one stream: nothing to refuse


def test_lagged_resume_is_bit_identical(tmp_path):
    # The pending step is part of the checkpoint: a run cut after its first evaluation and
    # resumed ends where the uncut run does.
    import os

    import esac_mjx

    class Stop(Exception):
        pass

    def stop(step, metrics):
        raise Stop()

    def run(logdir, **kw):
        return esac_mjx.train("point_mass_jax", TINY_SIZES["num_timesteps"],
                              config=presets.get("quick", **LAGGED), native_metrics=True,
                              num_envs=TINY_SIZES["num_envs"],
                              episode_length=TINY_SIZES["episode_length"], num_evals=2,
                              num_eval_envs=TINY_SIZES["num_eval_envs"], num_seeds=1,
                              checkpoint_logdir=str(logdir), **kw)

    _, params, _ = run(tmp_path / "full")
    with pytest.raises(Stop):
        run(tmp_path / "cut", progress_fn=stop)
    assert sorted(os.listdir(tmp_path / "cut")) == ["1"]
    _, resumed, _ = run(tmp_path / "cut", restore_checkpoint_path=str(tmp_path / "cut"))
    for x, y in zip(leaves(params), leaves(resumed)):
        np.testing.assert_array_equal(x, y)
