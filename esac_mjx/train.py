"""The trainer: one jitted `lax.scan` per epoch over (act -> MJX step -> ring insert -> updates),
with seeds as a vmapped leading axis of the whole state. The host loop around it (Brax's
`train` call: epochs, evaluation, checkpoints, progress) is esac_mjx.loop."""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from esac_mjx import diagnostics, envs, fastpath, hosts, normalization, replay, schedule
from esac_mjx.agent import Agent, AgentState, ExploreState
from esac_mjx.config import ESACConfig
from esac_mjx.evaluation import episode_stats
from esac_mjx.hosts import seed_sharding
from esac_mjx.metrics import Mean, cond_or_zeros, epoch_means, finite_per_seed, merge, weighted
from esac_mjx.policy import observe, policy_factory, seed_slice
from esac_mjx.probe import PROBE_SIZE, ProbeBatch, take_probe
from esac_mjx.streams import on_stream
from esac_mjx.validation import check_backend

__all__ = ["Trainer", "make_train", "params_of", "policy_factory", "seed_keys", "seed_slice"]

Metrics = dict[str, Any]
@flax.struct.dataclass
class SeedState:
    agent: AgentState
    explore: ExploreState
    replay: replay.Replay
    env: envs.EnvCarry
    key: jax.Array
    reset_key: jax.Array   # fixed for the run: the restart pool's key (cfg.reset_pool_size)
    probe: ProbeBatch
    # Running statistics of the observations the envs produced; None (no leaves, no ops) unless
    # cfg.normalize_observations. The replay keeps raw observations; see Trainer._observe.
    normalizer: normalization.RunningStats | None = None
    # lagged_updates: the last env step's transitions, inserted at the next iteration's start
    # (before its updates read the replay); None otherwise.
    pending: envs.Transition | None = None


@flax.struct.dataclass
class TrainState:
    seeds: SeedState       # every leaf has a leading seed axis
    env_steps: jax.Array   # shared by all seeds (they run in lockstep); kept unbatched so the
    grad_steps: jax.Array  # update schedule stays a real branch, not a both-sides select


class Trainer:
    """`make_train`'s product: pure `init(seed_keys)`, `epoch(state, length)` and `evaluate`."""

    def __init__(self, cfg: ESACConfig, env, *, num_envs: int, episode_length: int,
                 num_timesteps: int, num_eval_envs: int, eval_env=None):
        self.cfg, self.env, self.eval_env = cfg, env, eval_env if eval_env is not None else env
        self.num_envs, self.episode_length = num_envs, episode_length
        self.num_eval_envs = num_eval_envs
        self.obs_dim, self.action_dim = envs.env_dims(env)
        self.num_iterations = math.ceil(num_timesteps / num_envs)
        warm_iters = math.ceil(cfg.warmup_steps / num_envs)
        self.total_updates = max(self.num_iterations - warm_iters, 1) * cfg.updates_per_step
        # Iterations learn from env_steps (before their own step) >= learn_start: the default's
        # first is the one that reaches warm-up; lagged updates start there too, on a replay
        # that holds one step fewer (and never on an empty one).
        self.learn_start = (max(cfg.warmup_steps - num_envs, 1) if cfg.lagged_updates
                            else cfg.warmup_steps - num_envs)
        self.capacity = int(min(cfg.buffer_size,
                                max(self.num_iterations * num_envs, cfg.batch_size)))
        self.agent = Agent(cfg, self.obs_dim, self.action_dim, self.total_updates)
        self._epoch = jax.jit(self._epoch_impl, static_argnums=(1, 2), donate_argnums=0)
        self._sharded: dict[jax.sharding.Mesh, Callable] = {}
        self._evaluate = jax.jit(jax.vmap(self._evaluate_one))
        self._diagnose = jax.jit(jax.vmap(self._diagnose_one))
        self._init: dict[jax.sharding.Sharding, Callable] = {}

    # ---------------------------------------------------------------- init
    def init_seed(self, key: jax.Array) -> SeedState:
        k_agent, k_ex, k_env, k_run, k_reset, k_probe = jax.random.split(key, 6)
        n, start = self.num_envs, self.learn_start  # slots holding data at the first update:
        filled = min(self.capacity, math.ceil(max(start, 0) / n) * n
                     + (0 if self.cfg.lagged_updates else n))
        probe = ProbeBatch(jax.random.randint(k_probe, (PROBE_SIZE,), 0, filled),
                           jnp.zeros((PROBE_SIZE, self.obs_dim)),
                           jnp.zeros((PROBE_SIZE, self.action_dim)))
        stats = (normalization.init(jax.ShapeDtypeStruct((self.obs_dim,), jnp.float32))
                 if self.cfg.normalize_observations else None)
        return SeedState(
            agent=self.agent.init(k_agent),
            explore=self.agent.init_explore(k_ex, self.num_envs),
            replay=replay.create(self.capacity, self.obs_dim, self.action_dim),
            env=envs.reset(self.env, k_env, self.num_envs),
            key=k_run, reset_key=k_reset, probe=probe, normalizer=stats,
            pending=(envs.no_transitions(self.num_envs, self.obs_dim, self.action_dim)
                     if self.cfg.lagged_updates else None))

    def init(self, seed_keys: jax.Array, devices: list | None = None) -> TrainState:
        """Train state of len(seed_keys) seeds, the seed axis sharded over `devices` (default:
        every device, or the most that divide the seed count evenly)."""
        sharding = seed_sharding(seed_keys.shape[0], devices)
        if sharding not in self._init:
            self._init[sharding] = jax.jit(jax.vmap(self.init_seed), out_shardings=sharding)
        # numpy in: every process passes the same keys, which jit then treats as replicated
        seeds = self._init[sharding](np.asarray(seed_keys))
        zero = jnp.zeros((), jnp.int32)
        return _placed(TrainState(seeds, zero, jnp.copy(zero)), sharding)

    # ---------------------------------------------------------------- one epoch
    def compile_epoch(self, ts: TrainState, length: int) -> None:
        """Compile epoch(ts, length)'s program now (it is then cached, so the call itself does not
        compile): lets benchmarks compile several programs at once, in threads, before timing."""
        for plan in set(self.plans(ts, length)):
            self.program(ts).lower(ts, length, plan).compile()

    def program(self, ts: TrainState) -> Callable:
        """The jitted epoch(ts, length) for ts's placement. On one device, the vmapped epoch. On
        several, the same epoch under shard_map over the seed axis: each device runs the program
        on its own seeds and nothing is partitioned across devices, so custom kernels (Pallas
        calls, which XLA's partitioner would gather onto every device) stay per device too.
        Its replication typing is off: the counters (out_specs P()) advance alike on every device,
        and the conditionals' zero branches are built unvarying, which the typing would reject."""
        mesh = getattr(ts.seeds.key.sharding, "mesh", None)
        if mesh is None or mesh.size == 1:
            return self._epoch
        if mesh not in self._sharded:
            P = jax.sharding.PartitionSpec
            spec = TrainState(P(*mesh.axis_names), P(), P())
            local = lambda t, length, plan=None: jax.shard_map(
                lambda t: self._epoch_impl(t, length, plan), mesh=mesh, in_specs=(spec,),
                out_specs=(spec, P(*mesh.axis_names)), check_vma=False)(t)
            self._sharded[mesh] = jax.jit(local, static_argnums=(1, 2), donate_argnums=0)
        return self._sharded[mesh]

    def epoch(self, ts: TrainState, length: int) -> tuple[TrainState, Metrics]:
        return self.program(ts)(ts, length, self.plan(ts, length))

    def plan(self, ts: TrainState, length: int) -> schedule.Plan | None:
        """The static schedule's program for this epoch (static_schedule; reads the counters
        back to the host), or None: the general one."""
        return self.plans(ts, length, 1)[0]

    def plans(self, ts: TrainState, length: int, epochs: int = 3) -> list[schedule.Plan | None]:
        """The plans of the next `epochs` epochs of `length` from ts (what compile_epoch
        compiles ahead)."""
        if not self.cfg.static_schedule:
            return [None]
        counters = (int(hosts.to_host(ts.env_steps)), int(hosts.to_host(ts.grad_steps)))
        return schedule.plans(*counters, length, epochs, cfg=self.cfg, num_envs=self.num_envs,
                              learn_start=self.learn_start)

    def _epoch_impl(self, ts: TrainState, length: int, plan: schedule.Plan | None = None):
        """Every metric has a leading seed axis: nothing in an epoch reduces across seeds. With
        a plan, each scan step runs one period of iterations with their due flags fixed."""
        pool = self._reset_pool(ts)
        if plan is None:
            ts, per_iter = jax.lax.scan(lambda t, _: self._iteration(t, pool), ts, None,
                                        length=length)
        else:
            flags = schedule.dues(plan, self.cfg.policy_delay, self.cfg.updates_per_step)
            ts, per_iter = schedule.scan_periods(
                lambda t, dues: self._iteration(t, pool, dues), ts, length, flags)
        agent = ts.seeds.agent
        metrics = epoch_means(per_iter, length, ts.seeds.key.shape[0])
        metrics["alpha"] = jnp.exp(agent.log_alpha)
        metrics["buffer_size"] = ts.seeds.replay.size
        metrics["params_finite"] = finite_per_seed((agent.policy, agent.critic, agent.log_alpha))
        return ts, metrics

    def _reset_pool(self, ts: TrainState) -> Any:
        """Each seed's restart pool (cfg.reset_pool_size states), or None (then envs.step draws a
        fresh reset, or the env's own auto_reset pool, every step). The same states all run long:
        they come from the seed's fixed reset_key, recomputed (one batched reset) at each epoch's
        start rather than stored, so how the run is split into epochs changes nothing."""
        P = self.cfg.reset_pool_size
        if P == 0 or hasattr(self.env, "auto_reset"):
            return None
        return jax.vmap(lambda k: envs.reset_pool(self.env, k, P))(ts.seeds.reset_key)

    # ---------------------------------------------------------------- one iteration
    def _iteration(self, ts: TrainState, pool: Any, dues: tuple[bool, ...] | None = None
                   ) -> tuple[TrainState, dict[str, Mean]]:
        """Every seed acts and steps its envs once and (after warm-up) learns: from the replay
        with this step's transitions in it, or (lagged_updates) from the one before, so the two
        halves share no data and update_stream can run them side by side. `dues` (a static
        epoch's iteration, past warm-up): each update's policy step known, no conditionals."""
        cfg, n, start = self.cfg, self.num_envs, self.learn_start
        if dues is None:
            warm = ts.env_steps < cfg.warmup_steps
            on, first = ts.env_steps >= start, ts.env_steps < max(start + n, 1)
        else:
            warm, on, first = False, True, False
        keys = jax.vmap(lambda k: jax.random.split(k, 5))(ts.seeds.key)
        collect = jax.vmap(lambda ss, k, p: self._collect(ss, warm, k, p))
        if cfg.lagged_updates:  # learn from the replay as it was before this env step
            # The last step's transitions go in first, so the insert writes the replay in place
            # and the updates only read it; acting and the env step never touch it, so nothing
            # orders them after the updates (update_stream runs the two side by side).
            insert = jax.named_scope("replay")(
                lambda rb, tr: replay.insert(rb, *tr, valid=ts.env_steps > 0))
            seeds = ts.seeds.replace(replay=jax.vmap(insert)(ts.seeds.replay, ts.seeds.pending))
            if dues is None:
                learn = on_stream(self._learn_from, cfg.update_stream)
                agent, probe, g, learned = learn(seeds, ts.grad_steps, keys[:, 4], on, first)
            else:  # Python flags: bound, not passed (the call would trace them as arrays)
                learn = on_stream(lambda s, g, k: self._learn_from(s, g, k, True, False, dues),
                                  cfg.update_stream)
                agent, probe, g, learned = learn(seeds, ts.grad_steps, keys[:, 4])
            seeds, collected = collect(seeds, keys, pool)
        else:
            seeds, collected = collect(ts.seeds, keys, pool)
            agent, probe, g, learned = self._learn_from(seeds, ts.grad_steps, keys[:, 4], on,
                                                        first, dues)
        seeds = seeds.replace(agent=agent, probe=probe)
        return TrainState(seeds, ts.env_steps + n, g), merge(collected, learned)

    def _learn_from(self, seeds: SeedState, g: jax.Array, keys: jax.Array, on: Any, first: Any,
                    dues: tuple[bool, ...] | None = None):
        """The updates where `on` (past warm-up), the probe batch drawn at the `first` one: the
        agent, probe, step count and metrics they leave. The replay (and the rest of `seeds`) is
        only read, not carried through the conditional."""
        def learn(carry):
            agent, probe, g = carry
            probe = jax.vmap(take_probe, in_axes=(0, 0, None))(probe, seeds.replay, first)
            (ss, g), m = self._learn(seeds.replace(agent=agent, probe=probe), g, keys, dues)
            return (ss.agent, ss.probe, g), m

        (agent, probe, g), m = cond_or_zeros(on, learn, (seeds.agent, seeds.probe, g))
        return agent, probe, g, m

    def _collect(self, ss: SeedState, warm: jax.Array, keys: jax.Array, pool: Any):
        """One seed: act, step the envs, insert the transitions (lagged_updates: keep them
        pending for the next iteration). `keys` is the seed key's 5-way split (the next key,
        acting's, the env's, head redraws', the updates'). Returns the seed's state and its
        metrics."""
        key, k_act, k_env, k_head = keys[0], keys[1], keys[2], keys[3]
        action, explore, info = self._act(ss, warm, k_act)
        with jax.named_scope("env_step"):  # a part's name in profiles (benchmarks.trace)
            env_c, tr, done, finished = envs.step(self.env, ss.env, action, k_env,
                                                  self.episode_length, pool=pool)
        explore = explore.redraw_heads(done, k_head, self.cfg.num_heads)
        if self.cfg.lagged_updates:  # inserted at the next iteration's start
            rb, pending = ss.replay, tr
        else:
            with jax.named_scope("replay"):
                rb, pending = replay.insert(ss.replay, *tr), None
        # As Brax: the statistics take in the observations just acted on (acting used the old
        # ones), so this iteration's updates already use them.
        stats = ss.normalizer
        if stats is not None:
            stats = normalization.update(stats, tr.obs)
        n_done = done.sum()
        # A finished episode's length is the step count it had before this step, plus this one.
        lengths = jnp.where(done > 0, ss.env.steps + 1, 0).astype(jnp.float32)
        ended = {"train_episode_return": Mean(finished.sum() / jnp.maximum(n_done, 1.0) * n_done,
                                              n_done),
                 "train_episode_length": Mean(lengths.sum(), n_done)}
        metrics = merge(weighted(info, 1.0 - jnp.asarray(warm, jnp.float32)), ended)
        return (ss.replace(env=env_c, explore=explore, replay=rb, key=key, normalizer=stats,
                           pending=pending), metrics)

    def _act(self, ss: SeedState, warm: jax.Array, key: jax.Array):
        """Uniform random actions during warm-up, the agent's acting rule after it. Both draw
        from `key`: exactly one of the two actions is used."""
        uniform = jax.random.uniform(key, (self.num_envs, self.action_dim), minval=-1.0,
                                     maxval=1.0)

        def policy_act(carry):
            _, ex = carry
            a, ex, info = self.agent.act(ss.agent, ex, self._observe(ss, ss.env.state.obs), key)
            return (a, ex), info

        acting = (not warm) if isinstance(warm, bool) else ~warm
        (action, explore), info = cond_or_zeros(acting, policy_act, (uniform, ss.explore))
        return action, explore, info

    def _learn(self, seeds: SeedState, g: jax.Array, keys: jax.Array,
               dues: tuple[bool, ...] | None = None):
        """cfg.updates_per_step gradient steps of every seed; metrics summed over them. With
        `dues`, in blocks whose policy steps are unrolled where due (`schedule.block`)."""
        def update_all(carry, flags):
            seeds, g = carry
            ms = []
            for due in flags:
                one = lambda ss, key: self._update(ss, jax.random.fold_in(key, g), g, due)
                seeds, m = jax.vmap(one)(seeds, keys)
                g = g + 1
                ms.append(m)
            return (seeds, g), jax.tree_util.tree_map(lambda *x: sum(x), *ms)

        flags = (None,) if dues is None else dues[:schedule.block(dues)]
        (seeds, g), m = jax.lax.scan(lambda c, _: update_all(c, flags), (seeds, g), None,
                                     length=self.cfg.updates_per_step // len(flags))
        return (seeds, g), jax.tree_util.tree_map(lambda x: x.sum(0), m)

    def _update(self, ss: SeedState, key: jax.Array, g: jax.Array, due: bool | None = None):
        """One gradient step (critic; policy + targets every policy_delay, or where `due`;
        alpha every alpha_delay) of one seed."""
        ag, cfg = self.agent, self.cfg
        k_batch, k_critic, k_policy, k_alpha = jax.random.split(key, 4)
        with jax.named_scope("replay"):
            batch = replay.sample(ss.replay, k_batch, cfg.batch_size)
        # Raw in the replay: the current statistics apply to old and new transitions alike.
        batch = batch._replace(obs=self._observe(ss, batch.obs),
                               next_obs=self._observe(ss, batch.next_obs))
        st, m_critic = ag.critic_step(ss.agent, batch, k_critic)

        def every(n: int, step: Callable, st: AgentState, k: jax.Array, cheap: bool = False,
                  due: bool | None = None):
            if n == 1:  # no lax.cond: on a GPU each one reads its predicate back to the host
                st, m = step(st, batch, k)
                return st, weighted(m, 1.0)
            on = (g % n) == 0 if due is None else due  # a Python bool: no conditional
            if cheap:  # computed every update, kept where due: no conditional either
                new, m = step(st, batch, k)
                return jax.tree.map(lambda a, b: jnp.where(on, a, b), new, st), weighted(m, on)
            st, m = cond_or_zeros(on, lambda s: step(s, batch, k), st)
            return st, weighted(m, on)

        st, m_policy = every(cfg.policy_delay, ag.policy_step, st, k_policy, due=due)
        st, m_alpha = every(cfg.alpha_delay, ag.alpha_step, st, k_alpha, ag.actor.cheap_entropy)
        return ss.replace(agent=st), merge(weighted(m_critic, 1.0), m_policy, m_alpha)

    @staticmethod
    def _observe(ss: SeedState, obs: jax.Array) -> jax.Array:
        """obs as the seed's networks take it: normalised with its running statistics, or as it
        is (no op) without normalize_observations."""
        return observe(ss.normalizer, obs)

    # ---------------------------------------------------------------- evaluation
    def _evaluate_one(self, policy, critic, stats, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Return and length of the first episode of each of num_eval_envs envs under the
        deterministic rule."""
        act = lambda obs, k: self.agent.deterministic_action(policy, critic, observe(stats, obs), k)
        return episode_stats(act, self.eval_env, self.num_eval_envs, self.episode_length, key)

    def _diagnose_one(self, agent_state: AgentState, init_critic, stats, obs, act, key):
        obs = observe(stats, obs)  # the probe holds raw observations: today's statistics apply
        q0 = jax.vmap(self.agent.critic_net.apply, in_axes=(0, None, None))(init_critic, obs, act)
        return diagnostics.probe_diagnostics(self.agent, agent_state, obs, act, key,
                                             diagnostics.critic_distance(q0))

    def diagnose(self, ts: TrainState, init_critic, probe: tuple[jax.Array, jax.Array],
                 keys: jax.Array) -> Metrics:
        """Ensemble diagnostics per seed on a fixed probe batch (obs, actions), each (S, B, ...);
        critic distance also relative to the critics at initialisation (`init_critic`)."""
        return self._diagnose(ts.seeds.agent, init_critic, ts.seeds.normalizer, probe[0],
                              probe[1], np.asarray(keys))

    def probe_ready(self, ts: TrainState) -> bool:
        """Whether the probe batch has been drawn (learning has started)."""
        return int(hosts.to_host(ts.env_steps)) >= max(self.cfg.warmup_steps, 1)

    def probe_batch(self, ts: TrainState) -> tuple[jax.Array, jax.Array]:
        """Each seed's fixed probe (obs (S, P, obs), actions (S, P, d)); see ProbeBatch."""
        return ts.seeds.probe.obs, ts.seeds.probe.action

    def evaluate(self, ts: TrainState, keys: jax.Array) -> jax.Array:
        """Each seed's evaluation returns (S, num_eval_envs), one key a seed."""
        return self.evaluate_stats(ts, keys)[0]

    def evaluate_stats(self, ts: TrainState, keys: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Each seed's evaluation returns and episode lengths, both (S, num_eval_envs)."""
        ag = ts.seeds.agent
        return self._evaluate(self.agent.acting_policy(ag), ag.critic, ts.seeds.normalizer,
                              np.asarray(keys))


def _placed(ts: TrainState, sharding) -> TrainState:
    """Commit the state where epoch outputs come back (seed axis on `sharding`, counters
    replicated), so every epoch hits the same compiled program instead of recompiling for
    whatever layout or placement XLA picked."""
    if len(sharding.device_set) == 1:
        dev = next(iter(sharding.device_set))
        return jax.device_put(ts, dev)
    rep = jax.sharding.NamedSharding(sharding.mesh, jax.sharding.PartitionSpec())
    return TrainState(jax.device_put(ts.seeds, sharding), jax.device_put(ts.env_steps, rep),
                      jax.device_put(ts.grad_steps, rep))


def make_train(config: ESACConfig, env: envs.Env, **kwargs: Any) -> Trainer:
    """The trainer of `config` on `env`, its fast_path resolved for the default device."""
    config = fastpath.resolve(config.validate(), fastpath.is_hopper(jax.devices()[0]),
                              *envs.env_dims(env))
    check_backend(config, jax.default_backend())
    return Trainer(config, env, **kwargs)


def seed_keys(seed: int, num_seeds: int) -> jax.Array:
    """Seed s + i gets PRNGKey(s + i): slice i of a multi-seed run is the single-seed run s + i."""
    return jnp.stack([jax.random.PRNGKey(seed + i) for i in range(num_seeds)])


def params_of(trainer: Trainer, ts: TrainState) -> dict[str, Any]:
    """What `train` returns and make_policy takes; with normalize_observations also the
    observation statistics, under "normalizer" (Brax returns them beside its policy params)."""
    params = trainer.agent.policy_params(ts.seeds.agent)
    if ts.seeds.normalizer is not None:
        params["normalizer"] = ts.seeds.normalizer
    return params
