"""MuJoCo Playground envs by name (`playground:CheetahRun`), an optional extra:
`pip install -e '.[playground]'` (package `playground`, import `mujoco_playground`; it brings
warp-lang, ~400 MB, so the base install never imports it).

Envs load with `impl="jax"` (MJX) unless asked for `impl="warp"` (needs mujoco-warp; Playground's
own default). An env instance loaded with `registry.load` is taken as it is, with its impl.
Playground's `State` already has `obs`, `reward`, `done` and flax's `replace`, so `PlaygroundEnv`
forwards `reset` / `step` (their states gain Brax's `pipeline_state`, q and qd, for esac-render)
and adds what code reads from a Brax env (`action_size`, `observation_size`, `dt`,
`sys.mj_model`), plus `auto_reset`, which `envs.step` uses to restart finished episodes cheaply
(see `PlaygroundEnv`). Dict observations (the locomotion envs': 'state', 'privileged_state')
give the agent one of their arrays, `obs_key` ('state' by default, Playground's policy input).

Only Playground's public API is used (`registry`, `State`, `MjxEnv`). The dm_control-suite envs
ship with the package. Locomotion and manipulation envs need MuJoCo Menagerie's robot assets,
which Playground's `load` git-clones on first use and reads from disk after; where that download
cannot be made (an offline machine) they fail with a RuntimeError that says so."""
from __future__ import annotations

import functools
import importlib.util
import json
import subprocess
import sys
from collections.abc import Mapping
from typing import Any

import flax.struct
import jax

from esac_mjx.envs import Joints

PREFIX = "playground:"
INSTALL = "install with pip install -e '.[playground]'"
EXAMPLE = "playground:CheetahRun"
IMPLS = ("jax", "warp")
DEFAULT_OBS_KEY = "state"   # Playground's (and Brax's networks') policy observation key


def _registry():
    try:
        from mujoco_playground import registry
    except ImportError as e:
        raise ImportError(f"MuJoCo Playground envs ({PREFIX}<Name>) need the optional extra "
                          f"'playground' (import mujoco_playground), which is not installed: "
                          f"{INSTALL}") from e
    return registry


def _bare(name: str) -> str:
    return name[len(PREFIX):] if name.startswith(PREFIX) else name


def available() -> bool:
    try:
        _registry()
    except ImportError:
        return False
    return True


def names() -> list[str]:
    """`playground:<Name>` of every dm_control-suite env ([] when the extra is not installed)."""
    if not available():
        return []
    return [PREFIX + n for n in _registry().dm_control_suite.ALL_ENVS]


def _offline_error(name: str, cause: BaseException) -> RuntimeError:
    return RuntimeError(
        f"{PREFIX}{name} needs a download that failed here: MuJoCo Menagerie's robot assets, which "
        f"Playground git-clones on first use, and an offline machine cannot make it "
        f"({type(cause).__name__}: {cause}). Use a dm_control-suite env, which ships with the "
        f"package, e.g. {EXAMPLE}; all of them: {names()}")


@functools.lru_cache(maxsize=8)
def _load(bare: str, overrides_json: str):
    """Playground's `registry.load`, cached so checking a name and then building it loads once.
    A locomotion / manipulation `load` first fetches Menagerie (a no-op once it is on disk); a
    download that fails becomes a clear RuntimeError."""
    try:
        return _registry().load(bare, config_overrides=json.loads(overrides_json))
    except (subprocess.SubprocessError, OSError) as e:  # the git clone Playground tried
        raise _offline_error(bare, e) from e


def _overrides(bare: str, impl: str, config_overrides: dict[str, Any] | None) -> str:
    if impl not in IMPLS:
        raise ValueError(f"impl={impl!r} is not allowed; choose one of {list(IMPLS)}")
    if impl == "warp" and importlib.util.find_spec("mujoco_warp") is None:
        raise ImportError("impl='warp' needs MuJoCo Warp (import mujoco_warp), which is not "
                          "installed: pip install mujoco-warp, or use impl='jax' (MJX)")
    overrides = {"impl": impl} if "impl" in _registry().get_default_config(bare) else {}
    overrides.update(config_overrides or {})
    return json.dumps(overrides, sort_keys=True)


def check_name(name: str, impl: str = "jax") -> None:
    """Raise unless `name` (`playground:<Name>` or `<Name>`) can be built here: ImportError with the
    install command when the extra is missing, ValueError naming the dm_control-suite envs when the
    name is unknown, RuntimeError when its assets need a download that cannot be made."""
    reg = _registry()
    bare = _bare(name)
    if bare in reg.dm_control_suite.ALL_ENVS:
        return
    if bare in reg.ALL_ENVS:
        _load(bare, _overrides(bare, impl, None))  # fetches the robot assets, or says why not
        return
    raise ValueError(f"unknown Playground environment {PREFIX}{bare}; dm_control-suite envs "
                     f"(no download needed): {names()}")


def make(name: str, *, impl: str = "jax", obs_key: str | None = None,
         config_overrides: dict[str, Any] | None = None, pool_size: int = 1024) -> PlaygroundEnv:
    """The Playground env `name` (`playground:<Name>` or `<Name>`) wrapped for the trainer, with
    `impl` "jax" (MJX) or "warp" (MuJoCo Warp, where installed). `config_overrides` go to
    Playground's config (e.g. {"ctrl_dt": 0.02}); `obs_key` picks the array of dict observations."""
    bare = _bare(name)
    check_name(bare, impl)
    overrides = _overrides(bare, impl, config_overrides)
    return PlaygroundEnv(bare, _load(bare, overrides), pool_size=pool_size, obs_key=obs_key)


def is_playground_env(env: Any) -> bool:
    """Whether `env` is a Playground `MjxEnv` (not ours: a `PlaygroundEnv` is already wrapped).
    Never imports Playground: an instance of it means the module is loaded already."""
    mod = sys.modules.get("mujoco_playground")
    return mod is not None and isinstance(env, mod.MjxEnv)


def from_instance(env: Any, *, obs_key: str | None = None, pool_size: int = 1024) -> PlaygroundEnv:
    """A Playground env instance (e.g. from `registry.load`) wrapped for the trainer."""
    return PlaygroundEnv(type(env).__name__, env, pool_size=pool_size, obs_key=obs_key)


@functools.cache
def _state_cls():
    from mujoco_playground import State

    @flax.struct.dataclass
    class PlaygroundState(State):
        """Playground's State (data, obs, reward, done, metrics, info) plus Brax's
        `pipeline_state` (q, qd from `data`), for code that renders Brax states."""

        @property
        def pipeline_state(self) -> Joints:
            return Joints(self.data.qpos, self.data.qvel)

    return PlaygroundState


def _wrap(state):
    cls = _state_cls()
    if type(state) is cls:
        return state
    return cls(state.data, state.obs, state.reward, state.done, state.metrics, state.info)


class _Sys:
    """`env.sys` as far as non-Brax code uses it: `mj_model`, and the MJX model's fields."""

    def __init__(self, env: Any):
        self.mj_model, self.mjx_model = env.mj_model, env.mjx_model

    def __getattr__(self, attr: str):
        if attr.startswith("__"):
            raise AttributeError(attr)
        return getattr(self.mjx_model, attr)


class PlaygroundEnv:
    """A Playground `MjxEnv` seen as the Brax env the trainer expects.

    `reset` / `step` are Playground's (`step` repeats the action `action_repeat` times, summing the
    rewards, as Brax's EpisodeWrapper does; the dm_control-suite configs all use 1). The trainer
    applies the time limit itself, so `episode_length` (Playground's, 1000 for the suite) is only
    information: pass it as the trainer's `episode_length` to match Playground's episodes.

    `auto_reset(key, n)` gives n states to restart finished episodes from, drawn from a pool of
    `pool_size` states made once by `reset` (0: call `reset` every time). Playground resets can be
    costly (CheetahRun's settles the model for 200 physics steps) and `envs.step` computes its
    restart states on every env step, which made CheetahRun ~270x slower on a CPU. `reset` itself
    stays exact: initial states and evaluation episodes use it."""

    backend = "mjx"

    def __init__(self, name: str, env: Any, *, pool_size: int = 1024, obs_key: str | None = None):
        self.name, self.env, self.pool_size = name, env, int(pool_size)
        self._pool = None
        obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs
        self.obs_key = None
        if isinstance(obs, Mapping):
            key = obs_key if obs_key is not None else DEFAULT_OBS_KEY
            if key not in obs:
                raise ValueError(
                    f"{PREFIX}{name} has dict observations (keys {sorted(obs)}) and no key "
                    f"obs_key={key!r}; pass obs_key= one of {sorted(obs)}")
            self.obs_key, obs = key, obs[key]
        elif obs_key is not None:
            raise ValueError(f"obs_key={obs_key!r} given, but {PREFIX}{name} has one observation "
                             f"array, not a dict; leave obs_key out")
        if len(obs.shape) != 1:
            raise ValueError(f"{PREFIX}{name} has observations of shape {tuple(obs.shape)}; the "
                             f"trainer needs a flat vector")
        self.observation_size = int(obs.shape[0])
        cfg = getattr(env, "_config", None)
        self.episode_length = (int(cfg.episode_length)
                               if cfg is not None and "episode_length" in cfg else None)
        self.action_repeat = (int(cfg.action_repeat)
                              if cfg is not None and "action_repeat" in cfg else 1)

    def __repr__(self) -> str:
        key = f", obs_key={self.obs_key!r}" if self.obs_key else ""
        return f"PlaygroundEnv({PREFIX}{self.name}, impl={self.impl}{key})"

    @property
    def impl(self) -> str:
        impl = getattr(self.env.mjx_model, "impl", None)
        return getattr(impl, "value", str(impl))

    # ---------------------------------------------------------------- what the trainer uses
    @property
    def action_size(self) -> int:
        return int(self.env.action_size)

    def reset(self, rng: jax.Array):
        return self._wrap(self.env.reset(rng))

    def step(self, state, action: jax.Array):
        # Playground's step reads its own observation dict back (some envs keep history in it).
        state = self._unwrap(state)
        if self.action_repeat == 1:
            return self._wrap(self.env.step(state, action))
        reward, done = 0.0, 0.0
        for _ in range(self.action_repeat):
            state = self.env.step(state, action)
            reward = reward + state.reward
            done = jax.numpy.maximum(done, state.done)
        return self._wrap(state.replace(reward=reward, done=done))

    # The agent sees obs[obs_key]; the whole dict rides in info so the env gets it back.
    _FULL_OBS = "playground_obs"

    def _wrap(self, state):
        if self.obs_key is None:
            return _wrap(state)
        info = {**state.info, self._FULL_OBS: state.obs}
        return _wrap(state.replace(obs=state.obs[self.obs_key], info=info))

    def _unwrap(self, state):
        if self.obs_key is None:
            return state
        info = dict(state.info)
        return state.replace(obs=info.pop(self._FULL_OBS), info=info)

    def auto_reset(self, key: jax.Array, num: int):
        """`num` states to restart episodes from (batched like `jax.vmap(reset)`)."""
        if self.pool_size <= 0:
            return jax.vmap(self.reset)(jax.random.split(key, num))
        from esac_mjx import envs  # envs imports this module lazily; no cycle at import time
        return envs.take_from_pool(self._reset_pool(), key, num)

    def _reset_pool(self):
        # Built once, run eagerly even when first asked for inside a trace (the epoch's), so the
        # pool is a constant of the compiled program; a fixed key keeps every run (and a resumed
        # one) identical. Compiled ahead: calling the jitted reset under ensure_compile_time_eval
        # directly took twice as long to compile (CheetahRun on a CPU: 65 s against 30 s).
        if self._pool is None:
            with jax.ensure_compile_time_eval():
                keys = jax.random.split(jax.random.PRNGKey(0x5EED), self.pool_size)
            reset = jax.jit(jax.vmap(self.reset))
            exe = reset.lower(jax.ShapeDtypeStruct(keys.shape, keys.dtype)).compile()
            with jax.ensure_compile_time_eval():
                self._pool = exe(keys)
        return self._pool

    # ---------------------------------------------------------------- Brax-like extras
    @property
    def dt(self) -> float:
        return float(self.env.dt) * self.action_repeat

    @property
    def sys(self) -> _Sys:
        return _Sys(self.env)

    @property
    def unwrapped(self):
        return self.env

    def render(self, trajectory, *args: Any, **kwargs: Any):
        return self.env.render(trajectory, *args, **kwargs)

    def __getattr__(self, attr: str):
        if attr.startswith("_") or attr == "env":
            raise AttributeError(attr)
        return getattr(self.env, attr)  # mj_model, mjx_model, xml_path, sim_dt, ...
