"""Update schedules fixed when the epoch compiles (`static_schedule`). Past warm-up, which
updates of an epoch take the delayed policy step follows from the epoch's first gradient step
alone, so the host can pick a program with that pattern built in: no conditional for the policy
delay, for learning or for acting's warm-up (on a GPU each one reads its predicate back to the
host before the work after it can start)."""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class Plan(NamedTuple):
    """A static epoch's key: the policy delay's phase at its first update (grad step mod
    delay). Its program runs `period` iterations per scan step, each update's due flag known."""
    phase: int


def period(delay: int, updates_per_step: int) -> int:
    """Iterations after which the policy step's pattern over updates repeats."""
    return delay // math.gcd(delay, updates_per_step)


def dues(plan: Plan, delay: int, updates_per_step: int) -> tuple[tuple[bool, ...], ...]:
    """For each iteration of one period, each update's due flag: update u of iteration j is
    grad step phase + j * updates_per_step + u, due where it is a multiple of `delay`."""
    ups = updates_per_step
    return tuple(tuple((plan.phase + j * ups + u) % delay == 0 for u in range(ups))
                 for j in range(period(delay, ups)))


def block(flags: tuple[bool, ...]) -> int:
    """The shortest length b dividing len(flags) with flags[i] == flags[i % b]: the updates of
    one iteration scan in blocks of b, each block's due flags unrolled."""
    n = len(flags)
    return next(b for b in range(1, n + 1)
                if n % b == 0 and all(flags[i] == flags[i % b] for i in range(n)))


def plan(env_steps: int, grad_steps: int, length: int, *, settled: int, delay: int,
         updates_per_step: int) -> Plan | None:
    """The static program for an epoch of `length` iterations from these counters, or None (the
    general program) unless every iteration learns, acts on the policy and draws no probe
    (env_steps >= `settled`) and the length is a whole number of periods."""
    if env_steps < settled or length % period(delay, updates_per_step):
        return None
    return Plan(grad_steps % delay)


def plans(env_steps: int, grad_steps: int, length: int, epochs: int, *, cfg: Any,
          num_envs: int, learn_start: int) -> list[Plan | None]:
    """`plan` for each of the next `epochs` epochs of `length` from these counters, for a
    trainer of config `cfg` whose iterations learn from env_steps >= learn_start (a probe is
    drawn until learn_start + num_envs; acting is random until cfg.warmup_steps)."""
    settled = max(cfg.warmup_steps, learn_start + num_envs, 1)
    out = []
    for _ in range(epochs):
        out.append(plan(env_steps, grad_steps, length, settled=settled, delay=cfg.policy_delay,
                        updates_per_step=cfg.updates_per_step))
        env_steps, grad_steps = advance(env_steps, grad_steps, length, num_envs=num_envs,
                                        learn_start=learn_start,
                                        updates_per_step=cfg.updates_per_step)
    return out


def scan_periods(iteration: Callable, ts: Any, length: int,
                 flags: tuple[tuple[bool, ...], ...]) -> tuple[Any, Any]:
    """lax.scan of `length` iterations, each scan step one period: iteration(ts, dues) for each
    iteration's due flags in turn. The per-iteration outputs come back stacked (length, ...),
    as a plain scan's."""
    def body(t, _):
        outs = []
        for dues in flags:
            t, out = iteration(t, dues)
            outs.append(out)
        return t, jax.tree_util.tree_map(lambda *x: jnp.stack(x), *outs)

    ts, per = jax.lax.scan(body, ts, None, length=length // len(flags))
    return ts, jax.tree_util.tree_map(lambda x: x.reshape(length, *x.shape[2:]), per)


def advance(env_steps: int, grad_steps: int, length: int, *, num_envs: int, learn_start: int,
            updates_per_step: int) -> tuple[int, int]:
    """The counters after an epoch of `length` iterations: iterations from env_steps >=
    learn_start each take updates_per_step gradient steps."""
    learning = sum(env_steps + i * num_envs >= learn_start for i in range(length))
    return env_steps + length * num_envs, grad_steps + learning * updates_per_step
