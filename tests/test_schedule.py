"""static_schedule: epochs past warm-up run a program with each update's policy step fixed when
it compiles, and compute what the general program computes."""
from __future__ import annotations

import dataclasses
import itertools

import jax
import numpy as np
import pytest
from conftest import TINY, TINY_SIZES, abstract_state

from esac_mjx import envs, presets, schedule
from esac_mjx.train import make_train, seed_keys

# SAC (cheap to compile) with a delayed policy step, 3 updates an iteration: a period of two
# iterations whose updates' due flags do not repeat within one (T F T, then F T F). Its
# temperature steps every update (a Gaussian actor's delayed one keeps its conditional).
SCHEDULED = dict(TINY, policy_delay=2, updates_per_step=3, alpha_delay=1)


def trainer_of(**over):
    return make_train(presets.get("sac", **{**SCHEDULED, **over}),
                      envs.make_env("point_mass_jax"), **TINY_SIZES)


@pytest.mark.parametrize("delay,ups", [(1, 1), (2, 1), (2, 3), (3, 2), (4, 6), (5, 16)])
def test_due_flags_match_the_grad_step_rule(delay, ups):
    for phase in range(delay):
        flags = schedule.dues(schedule.Plan(phase), delay, ups)
        # three periods laid end to end give grad steps g0, g0 + 1, ... with g0 = phase
        got = [f for _ in range(3) for it in flags for f in it]
        assert got == [(phase + i) % delay == 0 for i in range(len(got))]
        for it in flags:  # a block repeats to the iteration's flags
            b = schedule.block(it)
            assert ups % b == 0 and it == it[:b] * (ups // b)
            assert all(it[:c] * (ups // c) != it for c in range(1, b) if ups % c == 0)


def test_plans_and_counters_follow_the_epochs():
    cfg = presets.get("sac", **SCHEDULED)
    n, start = 2, cfg.warmup_steps - 2
    env_steps, g = 0, 0
    for length in (3, 2, 4, 2):  # against stepping the counters one iteration at a time
        e1, g1 = schedule.advance(env_steps, g, length, num_envs=n, learn_start=start,
                                  updates_per_step=3)
        for _ in range(length):
            g += 3 if env_steps >= start else 0
            env_steps += n
        assert (e1, g1) == (env_steps, g)
    # the first epoch straddles warm-up (the general program); an odd length cannot hold whole
    # periods of 2
    assert schedule.plans(0, 0, 4, 3, cfg=cfg, num_envs=n, learn_start=start) == [
        None, schedule.Plan(1), schedule.Plan(1)]
    assert schedule.plans(8, 3, 3, 1, cfg=cfg, num_envs=n, learn_start=start) == [None]


def leaves(tree):
    return [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(tree)]


def test_static_epochs_compute_the_general_programs_function():
    general, static = trainer_of(), trainer_of(static_schedule=True)
    a, b = general.init(seed_keys(0, 2)), static.init(seed_keys(0, 2))
    plans = []
    for length in (2, 2, 2, 2):  # one length: each trainer compiles each of its programs once
        plans.append(static.plan(b, length))
        a, ma = general.epoch(a, length)
        b, mb = static.epoch(b, length)
        for k in ma:
            np.testing.assert_allclose(np.asarray(ma[k], float), np.asarray(mb[k], float),
                                       rtol=1e-5, atol=1e-6, err_msg=k)
    # all warm-up, then an epoch straddling it (both the general program), then two periods each
    assert plans == [None, None, schedule.Plan(1), schedule.Plan(1)]
    assert int(a.grad_steps) == int(b.grad_steps) == 15
    # not bitwise: XLA fuses the unrolled period differently (measured: 1.2e-7)
    for x, y in zip(leaves(a), leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


def conditionals(trainer, plan):
    text = trainer._epoch.lower(abstract_state(trainer, 1), 2, plan).as_text()
    return text.count("stablehlo.case") + text.count("stablehlo.if")


def test_static_epochs_hold_no_conditional():
    tr = trainer_of(static_schedule=True)
    assert conditionals(tr, None) >= 3  # learning, acting, the policy delay
    assert conditionals(tr, schedule.Plan(0)) == 0
    streamed = trainer_of(static_schedule=True, lagged_updates=True, update_stream=1)
    text = streamed._epoch.lower(abstract_state(streamed, 1), 2, schedule.Plan(1)).as_text()
    # one annotated call an iteration, the period's two unrolled
    assert text.count("_xla_stream_annotation") == schedule.period(2, 3) == 2


def test_static_schedule_refusal():
    cfg = presets.get("sac", **SCHEDULED)
    with pytest.raises(ValueError, match="static_schedule='yes' must be True or False"):
        dataclasses.replace(cfg, static_schedule="yes").validate()


def test_compile_epoch_compiles_the_plans_ahead():
    tr = trainer_of(static_schedule=True)
    ts = tr.init(seed_keys(0, 1))
    assert set(tr.plans(ts, 4)) == {None, schedule.Plan(1)}
    assert list(itertools.islice(tr.plans(ts, 4, 5), 5)) == [None] + [schedule.Plan(1)] * 4
