"""Environments: Brax's MJX envs by name, one embedded MJX task (and its plain-JAX twin for fast
smoke runs), MuJoCo Playground's envs as `playground:<Name>` (optional extra, see
`esac_mjx.playground`), and the vectorised env step with auto-reset that keeps the true next
observation (truncation bootstraps, termination does not)."""
from __future__ import annotations

import contextlib
import functools
from collections.abc import Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

BRAX_ENVS = ("ant", "halfcheetah", "hopper", "walker2d", "humanoid", "reacher", "pusher",
             "inverted_pendulum", "inverted_double_pendulum")
EMBEDDED_ENVS = ("point_mass", "point_mass_jax")
PLAYGROUND_PREFIX = "playground:"   # + a Playground env name, e.g. playground:CheetahRun
# Duck-typed, not a base class: a `brax.envs.Env` or `playground.PlaygroundEnv` (reset, step,
# action_size; optionally auto_reset), and its batched `brax.envs.State`.
Env = Any
State = Any

_POINT_MASS_XML = """
<mujoco model="point_mass">
  <option timestep="0.02"/>
  <worldbody>
    <body name="mass">
      <joint name="x" type="slide" axis="1 0 0" damping="1.0"/>
      <joint name="y" type="slide" axis="0 1 0" damping="1.0"/>
      <geom type="sphere" size="0.05" mass="0.3" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" gear="5" ctrlrange="-1 1" ctrllimited="true"/>
    <motor joint="y" gear="5" ctrlrange="-1 1" ctrllimited="true"/>
  </actuator>
</mujoco>
"""


class Joints(NamedTuple):
    """What esac-render reads from a pipeline state: joint positions and velocities."""
    q: jax.Array
    qd: jax.Array


def known_envs() -> list[str]:
    return list(EMBEDDED_ENVS + BRAX_ENVS + (PLAYGROUND_PREFIX + "<Name>",))


def default_episode_length(name: str) -> int:
    """Time limit when none is given: 100 for the embedded toy tasks (their episodes are short by
    design), else 1000, Brax's and Playground's episode length for their suites (and the
    paper's)."""
    return 100 if name in EMBEDDED_ENVS else 1000


def check_name(name: str) -> None:
    """Raise before anything is built: ValueError naming the allowed envs for an unknown name;
    for `playground:<Name>`, Playground's own check (ImportError with the install command when the
    extra is missing, ValueError listing the suite, RuntimeError for an offline download)."""
    if name.startswith(PLAYGROUND_PREFIX):
        from esac_mjx import playground
        playground.check_name(name)
    elif name not in EMBEDDED_ENVS + BRAX_ENVS:
        raise ValueError(f"unknown environment {name!r}; known environments: {known_envs()}")


def _point_mass_cls():
    from brax.envs.base import PipelineEnv, State
    from brax.io import mjcf

    class PointMass(PipelineEnv):
        """Drive a 2-D point mass to the origin; reward -distance - 0.01 |a|^2, never terminates.
        Small enough to learn on a CPU in minutes, yet a real MJX pipeline."""

        def __init__(self, backend: str = "mjx", **kwargs: Any):
            kwargs.setdefault("n_frames", 5)
            super().__init__(sys=mjcf.loads(_POINT_MASS_XML), backend=backend, **kwargs)

        def reset(self, rng: jax.Array) -> State:
            k1, k2 = jax.random.split(rng)
            q = jax.random.uniform(k1, (2,), minval=-1.0, maxval=1.0)
            qd = 0.1 * jax.random.normal(k2, (2,))
            ps = self.pipeline_init(q, qd)
            z = jnp.zeros(())
            return State(ps, self._obs(ps), z, z, {})

        def step(self, state: State, action: jax.Array) -> State:
            ps = self.pipeline_step(state.pipeline_state, action)
            reward = -jnp.linalg.norm(ps.q) - 0.01 * jnp.sum(action**2)
            return state.replace(pipeline_state=ps, obs=self._obs(ps), reward=reward)

        def _obs(self, ps) -> jax.Array:
            return jnp.concatenate([ps.q, ps.qd])

    return PointMass


def _point_mass_jax_cls():
    from brax.envs.base import Env as BraxEnv
    from brax.envs.base import State

    class PointMassJax(BraxEnv):
        """point_mass's task and dynamics in plain JAX, without MJX: MuJoCo's Euler step of the
        damped slide joints (damping integrated implicitly, as MuJoCo does), 5 substeps per
        action. Its observations follow point_mass's to float32 rounding from the same key and
        actions (tests/test_envs.py); its programs compile ~2x faster, for smoke runs and CI.
        esac-render draws it with point_mass's MuJoCo model."""

        MASS, DAMPING, GEAR, DT, FRAMES = 0.3, 1.0, 5.0, 0.02, 5

        @property
        def observation_size(self) -> int:
            return 4

        @property
        def action_size(self) -> int:
            return 2

        @property
        def backend(self) -> str:
            return "jax"

        @property
        def dt(self) -> float:
            return self.DT * self.FRAMES

        @functools.cached_property
        def sys(self) -> Any:
            """point_mass's model (for rendering), built on first use: concrete arrays even
            when that use is inside a jit trace."""
            from brax.io import mjcf
            with jax.ensure_compile_time_eval():
                return mjcf.loads(_POINT_MASS_XML)

        def reset(self, rng: jax.Array) -> State:
            k1, k2 = jax.random.split(rng)   # the same draws as point_mass's reset
            q = jax.random.uniform(k1, (2,), minval=-1.0, maxval=1.0)
            qd = 0.1 * jax.random.normal(k2, (2,))
            z = jnp.zeros(())
            return State(Joints(q, qd), jnp.concatenate([q, qd]), z, z, {})

        def step(self, state: State, action: jax.Array) -> State:
            q, qd = state.pipeline_state
            force = self.GEAR * jnp.clip(action, -1.0, 1.0)
            inertia = self.MASS + self.DT * self.DAMPING   # implicit damping
            for _ in range(self.FRAMES):
                qd = qd + self.DT * (force - self.DAMPING * qd) / inertia
                q = q + self.DT * qd
            reward = -jnp.linalg.norm(q) - 0.01 * jnp.sum(action**2)
            return state.replace(pipeline_state=Joints(q, qd),
                                 obs=jnp.concatenate([q, qd]), reward=reward)

    return PointMassJax


@contextlib.contextmanager
def _model_on_local_device():
    """MJX's put_model defaults to jax.devices()[0], which in a multi-process run belongs to
    process 0: every other process would hold a model whose data it cannot address. Put it on
    this process's first local device instead (a no-op in a single-process run)."""
    if jax.process_count() == 1:
        yield
        return
    from brax.io import mjcf
    orig = mjcf.mjx.put_model
    mjcf.mjx.put_model = functools.partial(orig, device=jax.local_devices()[0])
    try:
        yield
    finally:
        mjcf.mjx.put_model = orig


def make_env(environment: Env | str, backend: str = "mjx", *, obs_key: str | None = None) -> Env:
    """A `brax.envs.Env` from an instance (returned as is) or a known name; `playground:<Name>`,
    or a Playground env instance, gives it wrapped for the trainer (`playground.PlaygroundEnv`;
    `obs_key` picks the array of dict observations, default 'state')."""
    from esac_mjx import playground  # imports mujoco_playground only when asked to build from it

    if playground.is_playground_env(environment):
        return playground.from_instance(environment, obs_key=obs_key)
    if not isinstance(environment, str):
        return environment
    with _model_on_local_device():
        return _make_named(environment, backend, obs_key)


def _make_named(environment: str, backend: str, obs_key: str | None = None) -> Env:
    if environment == "point_mass_jax":
        return _point_mass_jax_cls()()
    if environment in EMBEDDED_ENVS:
        return _point_mass_cls()(backend=backend)
    if environment in BRAX_ENVS:
        from brax import envs as brax_envs
        return brax_envs.get_environment(environment, backend=backend)
    if environment.startswith(PLAYGROUND_PREFIX):
        from esac_mjx import playground  # imports mujoco_playground only now
        return playground.make(environment, obs_key=obs_key)
    raise ValueError(f"unknown environment {environment!r}; known environments: {known_envs()}")


def env_dims(env: Env) -> tuple[int, int]:
    """(obs_dim, action_dim) without running an unjitted reset (Ant's takes ~50 s)."""
    s = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    return int(s.obs.shape[-1]), int(env.action_size)


class EnvCarry(NamedTuple):
    state: State            # batched brax State (E envs)
    steps: jax.Array        # (E,) int32 steps in the current episode
    ep_return: jax.Array    # (E,) return of the current episode so far


class Transition(NamedTuple):
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array     # true next observation, before any reset
    terminal: jax.Array
    truncation: jax.Array


def no_transitions(num_envs: int, obs_dim: int, action_dim: int) -> Transition:
    """num_envs all-zero transitions (a placeholder of the right shapes)."""
    z = lambda *shape: jnp.zeros((num_envs, *shape), jnp.float32)
    return Transition(z(obs_dim), z(action_dim), z(), z(obs_dim), z(), z())


def reset(env: Env, key: jax.Array, num_envs: int) -> EnvCarry:
    st = jax.vmap(env.reset)(jax.random.split(key, num_envs))
    z = jnp.zeros((num_envs,))
    return EnvCarry(st, jnp.zeros((num_envs,), jnp.int32), z)


def step(env: Env, c: EnvCarry, action: jax.Array, key: jax.Array, episode_length: int,
         skip_idle_reset: bool = False,
         pool: State | None = None) -> tuple[EnvCarry, Transition, jax.Array, jax.Array]:
    """Step every env; finished episodes restart from a reset state.
    Returns (carry, transition, done, return of each episode that ended here (else 0)).
    Restart states come from `pool` when given (a batch of reset states, see `reset_pool`),
    else from `env.auto_reset(key, E)` where the env has one (Playground envs: a pool of reset
    states, their resets being costly), else from `env.reset` on E fresh keys; with
    `skip_idle_reset`, drawn only on steps where some episode ends (same function)."""
    nst = jax.vmap(env.step)(c.state, action)
    steps = c.steps + 1
    terminal = nst.done.astype(jnp.float32)
    truncation = jnp.where(terminal > 0, 0.0, (steps >= episode_length).astype(jnp.float32))
    done = jnp.maximum(terminal, truncation)
    ep_return = c.ep_return + nst.reward
    tr = Transition(c.state.obs, action, nst.reward, nst.obs, terminal, truncation)
    auto_reset = getattr(env, "auto_reset", None)
    nst = nst.replace(done=jnp.zeros_like(nst.done))
    E = action.shape[0]
    if pool is not None:
        draw = lambda: take_from_pool(pool, key, E)
    elif auto_reset is not None:
        draw = lambda: auto_reset(key, E)
    else:
        draw = lambda: jax.vmap(env.reset)(jax.random.split(key, E))
    # Off by default: inside the trainer's epoch scan (one seed, unbatched) this cond made a CPU
    # SAC iteration 12.6x slower (97.5 vs 7.8 ms, benchmarks/RESULTS.md) though it saves ~15% of
    # a lone env step; the trainer's way to skip the reset is a pool (cfg.reset_pool_size).
    fresh = jax.lax.cond(done.any(), draw, lambda: nst) if skip_idle_reset else draw()
    sel = lambda f, o: jnp.where(done.reshape(done.shape + (1,) * (o.ndim - 1)) > 0, f, o)
    # Reset states replace finished ones leaf by leaf (the pytrees have identical structure).
    nst = jax.tree_util.tree_map(sel, fresh, nst)
    done_b = done > 0
    carry = EnvCarry(nst, jnp.where(done_b, 0, steps), jnp.where(done_b, 0.0, ep_return))
    return carry, tr, done, jnp.where(done_b, ep_return, 0.0)


def reset_pool(env: Env, key: jax.Array, size: int) -> State:
    """`size` reset states in one batch (exact `env.reset` draws) for `step(pool=...)`."""
    return jax.vmap(env.reset)(jax.random.split(key, size))


def take_from_pool(pool: State, key: jax.Array, num: int) -> State:
    """`num` states drawn uniformly (with replacement) from a batched pool of reset states. A
    state's own PRNG key (`info['rng']`, Playground's) is replaced by a fresh one, so two envs that
    restart from the same pool entry do not share a random stream."""
    k_idx, k_rng = jax.random.split(key)
    size = jax.tree_util.tree_leaves(pool)[0].shape[0]
    idx = jax.random.randint(k_idx, (num,), 0, size)
    st = jax.tree_util.tree_map(lambda x: x[idx], pool)
    info = getattr(st, "info", None)
    rng = info.get("rng") if isinstance(info, Mapping) else None
    if rng is not None and rng.shape == (num,) + k_rng.shape and rng.dtype == k_rng.dtype:
        st = st.replace(info={**info, "rng": jax.random.split(k_rng, num)})
    return st


# ------------------------------------------------------------ Brax's training wrappers, unbatched
class _Wrapper:
    """Forwards what it does not define to the env inside (dt, sys, render, auto_reset, ...)."""

    def __init__(self, env: Env):
        self.env = env

    @property
    def action_size(self) -> int:
        return int(self.env.action_size)

    def __getattr__(self, attr: str):
        if attr.startswith("__") or attr == "env":
            raise AttributeError(attr)
        return getattr(self.env, attr)


class ActionRepeat(_Wrapper):
    """Each action held for `repeat` env steps: rewards summed; done if any of them ended the
    episode (Brax's EpisodeWrapper keeps the last step's done); the state is the last one."""

    def __init__(self, env: Env, repeat: int):
        super().__init__(env)
        self.repeat = int(repeat)

    def reset(self, rng: jax.Array) -> State:
        return self.env.reset(rng)

    def step(self, state: State, action: jax.Array) -> State:
        def one(c, _):
            st, reward, done = c
            st = self.env.step(st, action)
            return (st, reward + st.reward, jnp.maximum(done, st.done)), None

        z = jnp.zeros_like(state.reward)
        (state, reward, done), _ = jax.lax.scan(one, (state, z, z), None, length=self.repeat)
        return state.replace(reward=reward, done=done)

    @property
    def dt(self):
        return self.env.dt * self.repeat


class DomainRandomization(_Wrapper):
    """Brax's domain randomisation for the trainer's own vmap: `randomization_fn(model, rng=keys)`
    is called once, as Brax's DomainRandomizationVmapWrapper does, with `num_models` keys, and
    returns (models, in_axes). Each episode then runs on one of those models, drawn at its reset
    and kept in the state (`info[MODEL_KEY]`), so a restart from a pool of reset states keeps the
    model it was reset with. (Brax ties model i to env slot i for the whole run.)

    The model is a Brax env's `sys`, or a Playground env's `mjx_model`, as each suite's own
    wrapper passes it; it is swapped in while the env steps, as those wrappers do."""

    MODEL_KEY = "randomized_model"

    def __init__(self, env: Env, randomization_fn: Any, key: jax.Array, num_models: int):
        super().__init__(env)
        self._target, self._attr = _model_holder(env)
        base = getattr(self._target, self._attr)
        self.num_models = int(num_models)
        self._models, self._in_axes = randomization_fn(base, rng=jax.random.split(key, num_models))

    def __getattr__(self, attr: str):
        if attr == "auto_reset":  # its restart states would lack the model index
            raise AttributeError(attr)
        return super().__getattr__(attr)

    def _model(self, idx: jax.Array):
        take = lambda ax, x: x if ax is None else jnp.take(x, idx, axis=ax)  # noqa: E731
        return jax.tree_util.tree_map(take, self._in_axes, self._models,
                                      is_leaf=lambda a: a is None)

    @contextlib.contextmanager
    def _swapped(self, idx: jax.Array):
        old = getattr(self._target, self._attr)
        setattr(self._target, self._attr, self._model(idx))
        try:
            yield
        finally:
            setattr(self._target, self._attr, old)

    def reset(self, rng: jax.Array) -> State:
        k_model, k_reset = jax.random.split(rng)
        idx = jax.random.randint(k_model, (), 0, self.num_models)
        with self._swapped(idx):
            st = self.env.reset(k_reset)
        return st.replace(info={**st.info, self.MODEL_KEY: idx})

    def step(self, state: State, action: jax.Array) -> State:
        idx = state.info[self.MODEL_KEY]
        with self._swapped(idx):
            st = self.env.step(state, action)
        return st.replace(info={**st.info, self.MODEL_KEY: idx})


def _model_holder(env: Env) -> tuple[Any, str]:
    """(object, attribute) holding the model that the env's step reads."""
    from esac_mjx import playground
    if isinstance(env, playground.PlaygroundEnv):
        return env.env.unwrapped, "_mjx_model"  # what Playground's own DR wrapper swaps
    if playground.is_playground_env(env):
        return env.unwrapped, "_mjx_model"
    unwrapped = getattr(env, "unwrapped", env)
    if not hasattr(unwrapped, "sys"):
        raise ValueError(f"randomization_fn needs a Brax env (with .sys) or a Playground env; "
                         f"got {type(env).__name__}")
    return unwrapped, "sys"
