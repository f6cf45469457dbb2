import gc
import os
import shutil
import tempfile

# Deterministic CPU numerics and few threads: CI has 2 cores.
os.environ.setdefault("XLA_FLAGS",
                      "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")
# The same programs recur across tests, test workers and the CLI subprocesses they start (e.g. a
# killed run and its resume): a persistent compilation cache, inherited by the subprocesses,
# compiles each once (measured: a tiny epoch's first call 32.8 s -> 12.1 s). Keys hash the whole
# program, so entries from older code are simply never hit.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      os.path.join(tempfile.gettempdir(), f"esac-mjx-test-jax-cache-{os.getuid()}"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# Tests run tiny programs, so compiling them costs far more than running them: skip XLA's
# expensive LLVM passes (measured on 2 cores, a tiny ESAC epoch's init + first epoch + first
# evaluation: 55 s -> 32 s to compile; running it got slower, 0.03 s -> 0.15 s). An env var so
# the CLI subprocesses the tests start compile the same way.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

# Tracing and lowering a trainer make millions of short-lived Python objects, and the collector's
# default thresholds rescan the long-lived ones (jax, brax, mujoco) over and over (measured on 2
# cores: a trainer's lowering 2.1 -> 1.6 s; test_lagged + test_paper_extras 90 -> 79 s).
gc.freeze()
gc.set_threshold(50_000, 50, 100)

import pytest

# One tiny CLI run shared by the run-output, render and sharding tests (each training costs a
# compile), on the plain-JAX twin of point_mass (the same task; its programs compile ~2x faster
# than MJX's). Four seeds, so the sharding test can split them over 2 processes x 2 devices.
TINY_RUN = ["--env", "point_mass_jax", "--num-timesteps", "64", "--num-envs", "2",
            "--num-evals", "2", "--episode-length", "8", "--num-eval-envs", "2",
            "--num-seeds", "4", "--hidden", "16,16",
            "--critic-hidden", "16,16", "--num-heads", "2", "--denoise-steps", "4",
            "--num-particles", "4", "--num-mc", "4", "--batch-size", "8", "--warmup-steps", "16",
            "--eval-candidates", "4", "--tide-window", "8"]


# One tiny trainer config and size set for the in-process trainer tests (trainer, hoist and
# checkpoint tests): one set of programs, compiled once per test worker (`tiny_trainer`) and
# found in the persistent cache by every other trainer built the same way.
TINY = dict(num_heads=2, hidden=(16, 16), critic_hidden=(16, 16), denoise_steps=4, num_particles=4,
            num_mc=4, eval_candidates=4, batch_size=16, buffer_size=1000, warmup_steps=8,
            alpha_delay=3, tide_window=16)
TINY_SIZES = dict(num_envs=2, episode_length=10, num_timesteps=80, num_eval_envs=2)


@pytest.fixture(scope="session")
def tiny_trainer():
    """A Trainer of TINY on point_mass_jax at TINY_SIZES, shared by a test worker's tests."""
    from esac_mjx import envs, presets
    from esac_mjx.train import make_train
    return make_train(presets.get("quick", **TINY), envs.make_env("point_mass_jax"), **TINY_SIZES)


def abstract_state(trainer, num_seeds: int):
    """trainer.init's TrainState for num_seeds seeds as shapes and dtypes: all that lowering a
    program needs, without compiling init (seconds a config)."""
    import jax
    import jax.numpy as jnp

    from esac_mjx.train import TrainState, seed_keys
    count = jax.ShapeDtypeStruct((), jnp.int32)
    return TrainState(jax.eval_shape(jax.vmap(trainer.init_seed), seed_keys(0, num_seeds)), count,
                      count)


@pytest.fixture
def optimized_compile(monkeypatch):
    """XLA's full optimisation for the epoch programs of a test whose epochs run long (a learning
    run of thousands of iterations), where running them, not compiling them, is the cost. Init,
    evaluation and diagnostics run a few times, so they keep the cheap compile (optimising them
    too cost 17.6 s of the learning test's 68 on 2 cores)."""
    import jax

    from esac_mjx.train import Trainer
    epoch = Trainer.epoch

    def optimized_epoch(self, ts, length):
        was = jax.config.read("jax_disable_most_optimizations")
        jax.config.update("jax_disable_most_optimizations", False)
        try:
            return epoch(self, ts, length)
        finally:
            jax.config.update("jax_disable_most_optimizations", was)
    monkeypatch.setattr(Trainer, "epoch", optimized_epoch)


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """The run directory of one TINY_RUN training, shared by every test worker (read only): the
    first worker to ask trains it while the others wait on a lock."""
    import fcntl

    from esac_mjx import cli
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the workers' common base
    d, done = root / "tiny_run" / "run", root / "tiny_run" / "done"
    with open(root / "tiny_run.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(d.parent, ignore_errors=True)  # a worker's failed attempt
            d.parent.mkdir()
            here = os.getcwd()
            os.chdir(d.parent)  # MuJoCo writes MUJOCO_LOG.TXT (a compiler warning) into the cwd
            try:
                assert cli.main(["--logdir", str(d), "--quiet", *TINY_RUN]) == 0
            finally:
                os.chdir(here)
            done.touch()
    return d
