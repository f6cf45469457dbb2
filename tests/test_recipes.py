"""benchmarks.recipes: every step of every recipe parses with its module's own argparse (a renamed
flag fails here, not on the GPU machine), bad usage exits 2 before anything is written, and the
runner keeps each step to its share of the budget."""
from __future__ import annotations

import argparse
import importlib
import signal
import textwrap
import time

import pytest

from benchmarks import recipes
from benchmarks.recipes import RECIPES, Recipe, Step


class Parsed(Exception):
    def __init__(self, ns: argparse.Namespace):
        self.ns = ns


STEPS = [(name, i, step) for name, r in RECIPES.items() for i, step in enumerate(r.steps)]


@pytest.mark.parametrize("name,i,step", STEPS, ids=[f"{n}-{i}-{s.module}" for n, i, s in STEPS])
def test_recipe_step_parses(name, i, step, monkeypatch):
    original = argparse.ArgumentParser.parse_args

    def parse_only(self, args=None, namespace=None):
        raise Parsed(original(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_only)
    argv = step.argv({**dict(RECIPES[name].params), "out": "/tmp/out"})
    with pytest.raises(Parsed) as got:
        importlib.import_module(step.module).main(argv)
    ns = got.value.ns
    if step.module in ("benchmarks.throughput", "benchmarks.xla_flags"):
        from benchmarks.throughput import METHODS, SETTINGS
        assert set(ns.methods.split(",")) <= set(METHODS), ns.methods
        settings = getattr(ns, "settings", None) or ns.setting
        assert set(settings.split(",")) <= set(SETTINGS), settings
    if step.module == "benchmarks.levers":
        from benchmarks.levers import overrides_of
        assert [overrides_of(v) for v in ns.variants.split(",")]  # every variant a known lever


def test_levers_recipe_times_each_lever_at_1_and_5_seeds(tmp_path, capsys):
    from benchmarks import levers
    values = dict(RECIPES["levers"].params)
    assert values["seeds"] == "1,5"
    got = [levers.overrides_of(v) for v in values["variants"].split(",")]
    assert got == [{}, {"hoist_first_layer": True}, {"precision": "bf16"},
                   {"precision": "bf16_act"}, {"chain_unroll": 20}]
    assert levers.overrides_of("hoist+bf16") == {"hoist_first_layer": True, "precision": "bf16"}
    out = tmp_path / "levers.jsonl"
    for bad, message in (("hoist,bf17", "variant part 'bf17' is not a lever"),
                         ("hoist", "--seeds '0' and --iters 100 must be integers >= 1")):
        seeds = "0" if bad == "hoist" else "1"
        with pytest.raises(SystemExit) as e:
            levers.main(["--variants", bad, "--seeds", seeds, "--out", str(out)])
        assert e.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # the sizes come from throughput.SETTINGS only
        levers.main(["--setting", "huge", "--out", str(out)])
    assert e.value.code == 2 and "--setting: invalid choice: 'huge'" in capsys.readouterr().err
    assert not out.exists()


def test_placeholders_fill_whole_words():
    step = RECIPES["experiments"].steps[0]
    values = {**dict(RECIPES["experiments"].params), "override": "hidden=16,16 num_heads=2",
              "out": "/tmp/o"}
    argv = step.argv(values)
    assert "hidden=16,16 num_heads=2" in argv          # one argument, as the shell's "$xo" was
    assert argv[argv.index("--num-timesteps") + 1] == "60000"


def test_experiments_steps_share_one_gpu():
    steps = RECIPES["experiments"].steps
    assert all(s.concurrent and s.stop_signal == signal.SIGINT for s in steps)
    fractions = [float(dict(s.env)["XLA_PYTHON_CLIENT_MEM_FRACTION"]) for s in steps]
    assert len(fractions) == 6 and sum(fractions) <= 0.95, fractions
    assert all("JAX_COMPILATION_CACHE_DIR" in dict(s.env) for s in steps)


@pytest.mark.parametrize("argv,message", [
    (["perf"], "unknown recipe 'perf'"),
    (["scaling", "10"], "SECONDS must be an integer above 10, got '10'"),
    (["scaling", "abc"], "got 'abc'"),
    (["scaling", "100", "seed=3"], "'seed=3' is not KEY=VALUE of this recipe's parameters (seeds,"),
    (["scaling", "100", "seeds"], "'seeds' is not KEY=VALUE"),
])
def test_bad_usage_exits_2_before_writing(argv, message, tmp_path, capsys):
    out = tmp_path / "out"
    argv = argv[:1] + [str(out)] + argv[1:] if len(argv) > 1 else argv + [str(out), "100"]
    with pytest.raises(SystemExit) as e:
        recipes.main(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


SLEEPER = textwrap.dedent('''
    import signal, sys, time
    name, seconds, mode = sys.argv[1], float(sys.argv[2]), sys.argv[3]
    def stop(*_):
        print("interrupted", name, flush=True)
        sys.exit(0)
    signal.signal(signal.SIGINT, signal.SIG_IGN if mode == "ignore" else stop)
    print(f"{time.time():.3f} start", name, flush=True)
    print("UserWarning: noise", flush=True)
    time.sleep(seconds)
    print("done", name, flush=True)
    sys.exit(3 if mode == "fail" else 0)
''')


def test_runner_limits_concurrency_and_failures(tmp_path, capsys):
    (tmp_path / "sleeper.py").write_text(SLEEPER)
    env = (("PYTHONPATH", str(tmp_path)),)

    def step(name, seconds, mode, **kw):
        return Step("sleeper", f"{name} {seconds} {mode}", log=f"{name}.log", env=env,
                    stop_signal=signal.SIGINT, **kw)

    recipe = Recipe("test", (step("a", 60, "stop", share=0.5, concurrent=True),
                             step("b", 60, "ignore", share=0.5, concurrent=True, grace_s=1),
                             step("c", 0.1, "fail")))
    t0 = time.monotonic()
    code = recipes.run_recipe(recipe, str(tmp_path / "out"), 16, {}, device_info=False)
    elapsed = time.monotonic() - t0
    logs = {n: (tmp_path / "out" / f"{n}.log").read_text() for n in "abc"}
    assert code == 1                                     # c failed; a and b were only stopped
    assert "interrupted a" in logs["a"] and "done a" not in logs["a"]
    assert "done b" not in logs["b"] and "interrupted" not in logs["b"]  # killed after its grace
    assert "done c" in logs["c"]
    assert not any("noise" in text for text in logs.values())
    starts = [float(logs[n].split()[0]) for n in "ab"]
    assert abs(starts[0] - starts[1]) < 1.5              # a and b ran at the same time
    assert elapsed < 10, elapsed                         # 3 s limit (6 s left x 0.5), 1 s grace, c
    shown = capsys.readouterr().out
    assert "done c" in shown and "start a" not in shown  # concurrent steps only go to their logs


def test_shared_flags_defaults_required_and_unknown():
    from experiments.cli_args import add_flags
    p = argparse.ArgumentParser()
    add_flags(p, env="ant", envs=["ant", "hopper"], num_envs=5, num_timesteps=None, override=[])
    a = p.parse_args(["--num-timesteps", "7", "--envs", "walker2d, hopper,", "--override", "x=1",
                      "--override", "y=2"])
    assert (a.env, a.envs, a.num_envs, a.num_timesteps) == ("ant", ["walker2d", "hopper"], 5, 7)
    assert a.override == ["x=1", "y=2"]
    assert p.parse_args(["--num-timesteps", "1"]).envs == ["ant", "hopper"]
    with pytest.raises(SystemExit):                      # num_timesteps=None: required
        p.parse_args([])
    with pytest.raises(KeyError, match="num_env"):
        add_flags(argparse.ArgumentParser(), num_env=5)
