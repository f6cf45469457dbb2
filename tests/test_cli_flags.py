"""esac-train's flags: --x/--no-x booleans, each default stated once in --help, --config FILE (a
new run from a saved config.json) and W&B logging, through a stand-in `wandb` module."""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import types

import numpy as np
import pytest

from esac_mjx import cli, cli_flags, presets, resume, runlog
from esac_mjx.config import ESACConfig


class FakeRun:
    def __init__(self, kw):
        self.kw, self.logged, self.finished = kw, [], None

    def log(self, data, step):
        self.logged.append((step, dict(data)))

    def finish(self, exit_code=0):
        self.finished = exit_code


class FakeWandb(types.ModuleType):
    def __init__(self, fail: bool = False):
        super().__init__("wandb")
        self.runs: list[FakeRun] = []
        self.fail = fail

    def init(self, **kw):
        if self.fail:
            raise RuntimeError("no W&B here")
        self.runs.append(FakeRun(kw))
        return self.runs[-1]


@pytest.fixture
def fake_wandb(monkeypatch):
    monkeypatch.delenv("WANDB_MODE", raising=False)
    m = FakeWandb()
    monkeypatch.setitem(sys.modules, "wandb", m)
    return m


def _scalars(row: dict) -> dict:
    """What TensorBoard and W&B get of a metrics.jsonl row: its finite numbers, but the seed."""
    return {k: v for k, v in row.items() if k != "seed" and isinstance(v, (int, float))
            and not isinstance(v, bool) and math.isfinite(v)}


def test_every_boolean_takes_both_forms():
    p = cli.build_parser()
    by_flag = {s: a for a in p._actions for s in a.option_strings}
    switches = [a for a in p._actions if a.nargs == 0 and a.dest != "help"]
    assert switches and all(isinstance(a, argparse.BooleanOptionalAction) for a in switches)
    bool_fields = [f.name for f in dataclasses.fields(ESACConfig) if isinstance(f.default, bool)]
    assert bool_fields and all(isinstance(by_flag["--" + n.replace("_", "-")],
                                          argparse.BooleanOptionalAction) for n in bool_fields)
    for a in switches:
        on, off = a.option_strings
        negated = a.dest.startswith("no_")  # --render is stored as no_render=False
        assert off == "--no-" + on[2:] and negated == isinstance(a, cli_flags.NegatedFlag)
        assert getattr(p.parse_args([on]), a.dest) == (not negated)
        assert getattr(p.parse_args([off]), a.dest) == negated
        assert getattr(p.parse_args([on, off]), a.dest) == negated  # the last one wins
        unset = getattr(p.parse_args([]), a.dest)
        assert unset is (None if a.dest.startswith("cfg_") else False)
    old = p.parse_args(["--no-render", "--no-checkpoint", "--quiet", "--fused-sampling"])
    assert old.no_render and old.no_checkpoint and old.quiet and old.cfg_fused_sampling is True
    # the summary names each change as it was spelled
    assert resume.describe_changes({"no_render": (None, False), "no_checkpoint": (False, True),
                                    "quiet": (None, True), "wandb": (None, False),
                                    "cfg_chain_unroll": (1, 2)}) == \
        "--render, --no-checkpoint, --quiet, --no-wandb, --chain-unroll 1 -> 2"


def test_help_states_each_default_once(capsys):
    from esac_mjx import render
    for main, parser in ((cli.main, cli.build_parser()), (cli.eval_main, cli.build_eval_parser()),
                         (render.main, render.build_parser())):
        with pytest.raises(SystemExit):
            main(["--help"])
        out = capsys.readouterr().out
        fmt = parser._get_formatter()
        texts = {a.dest: fmt._expand_help(a) for a in parser._actions if a.help}
        for dest, text in texts.items():
            a = next(a for a in parser._actions if a.dest == dest)
            assert text.count("(default") <= 1, text
            assert "(default: None)" not in text
            if dest.startswith("cfg_") or a.default not in (None, argparse.SUPPRESS):
                assert text.count("(default") == 1, text
        assert out.count("(default") == sum(t.count("(default") for t in texts.values())
    # config fields: ESACConfig's default, then each preset that sets another value
    base, quick = ESACConfig(), presets.get("quick")
    assert base.num_heads != quick.num_heads and base.gamma == quick.gamma
    heads = texts_of("cfg_num_heads")
    assert f"(default: {base.num_heads};" in heads and f"quick {quick.num_heads}" in heads
    assert texts_of("cfg_gamma").endswith(f"(default: {base.gamma})")
    assert "(default: off)" in texts_of("cfg_fused_sampling")
    assert "(default: on)" in texts_of("no_render") and "(default: off)" in texts_of("quiet")


def texts_of(dest: str) -> str:
    p = cli.build_parser()
    return p._get_formatter()._expand_help(next(a for a in p._actions if a.dest == dest))


def _record(**cli_over) -> dict:
    cfg = presets.get("quick", num_heads=2, hidden=(16, 16))
    return {"cli": {"env": "point_mass_jax", "preset": "quick", "num_timesteps": 64, "num_envs": 2,
                    "episode_length": 8, "num_seeds": 1, "seed": 0, "num_evals": 2,
                    "num_eval_envs": 2, "no_checkpoint": False, **cli_over},
            "overrides": {"num_heads": 2, "hidden": [16, 16]},
            "config": json.loads(json.dumps(dataclasses.asdict(cfg)))}


def test_config_file_refusals(tmp_path, capsys):
    never = tmp_path / "never"
    cases = {"missing": (None, "no such file"), "garbage": ("{not json", "not a readable JSON"),
             "no_cli": ({"config": {}}, 'needs a "cli" and a "config"')}
    rec = _record()
    rec["config"]["no_such_field"] = 1
    cases["unknown"] = (rec, "unknown \"config\" entries ['no_such_field']")
    rec = _record()
    rec["config"]["num_heads"] = "3"
    cases["type"] = (rec, "num_heads='3' is not an integer")
    rec = _record()
    rec["config"]["num_heads"] = 0
    cases["invalid"] = (rec, "num_heads=0 must be an integer >= 1")
    cases["preset"] = (_record(preset="nope"), "unknown preset 'nope'")
    cases["cli"] = (_record(num_envs=2.5), "num_envs=2.5 is not an integer")
    for name, (content, needle) in cases.items():
        path = tmp_path / f"{name}.json"
        if content is not None:
            path.write_text(content if isinstance(content, str) else json.dumps(content))
        assert cli.main(["--config", str(path), "--logdir", str(never)]) == 2, name
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, (name, err)
        assert err.startswith("esac-train: error: ") and not never.exists(), name
    (tmp_path / "ok.json").write_text(json.dumps(_record()))
    assert cli.main(["--config", str(tmp_path / "ok.json"), "--resume", str(tmp_path)]) == 2
    assert "give one of them" in capsys.readouterr().err


def test_config_file_plans_a_new_run(tiny_run, tmp_path, fake_wandb):
    """From a real run's config.json, planned only (nothing trains or is written)."""
    saved = json.loads((tiny_run / "config.json").read_text())
    new = tmp_path / "new"
    for source in (tiny_run / "config.json", tiny_run):  # the file, or its run directory
        argv = ["--config", str(source), "--logdir", str(new), "--num-heads", "3", "--seed", "7"]
        args = cli.build_parser().parse_args(argv)
        run_dir, cfg, overrides, old, changed = cli._plan(args, argv)
        assert (run_dir, old, changed) == (str(new), {}, {}) and not new.exists()
        assert resume.plain(dataclasses.asdict(cfg)) == {**saved["config"], "num_heads": 3}
        assert presets.get(args.preset, **overrides) == cfg  # what a --resume rebuilds
        assert {k: getattr(args, k) for k in saved["cli"]} == {**saved["cli"], "seed": 7}
    argv = ["--config", str(tiny_run), "--logdir", str(new), "--preset", "esac_flow"]
    args = cli.build_parser().parse_args(argv)
    _, cfg, _, _, _ = cli._plan(args, argv)  # another preset: it, with the run's own overrides
    tiny = saved["overrides"]  # JSON lists: ESACConfig holds them as tuples
    assert cfg == presets.get("esac_flow", **tiny) and "weight_temperature" not in tiny
    assert cfg.weight_temperature == ESACConfig().weight_temperature != \
        saved["config"]["weight_temperature"]  # quick's 50, gone with the preset
    argv = ["--resume", str(tiny_run), "--wandb", "--wandb-mode", "offline", "--no-overwrite"]
    args = cli.build_parser().parse_args(argv)
    *_, changed = cli._plan(args, argv)  # logging is an execution flag: allowed on resume
    assert changed == {"wandb": (None, True), "wandb_mode": (None, "offline")}


def test_runs_that_name_a_retired_field_still_plan(tiny_run, tmp_path):
    """A run directory written while an execution-only field existed (config.RETIRED_FIELDS)
    plans a new run from its config.json, and resumes, as if the field were not there."""
    import shutil

    from esac_mjx.config import RETIRED_FIELDS
    run = tmp_path / "old"
    shutil.copytree(tiny_run, run, ignore=shutil.ignore_patterns("*.lock"))
    saved = json.loads((run / "config.json").read_text())
    want = presets.get(saved["cli"]["preset"], **saved["overrides"])
    for part in ("config", "overrides"):
        saved[part].update({f: "columns" for f in RETIRED_FIELDS})
    (run / "config.json").write_text(json.dumps(saved))
    for argv in (["--config", str(run), "--logdir", str(tmp_path / "new")],
                 ["--resume", str(run)]):
        args = cli.build_parser().parse_args(argv)
        _, cfg, overrides, _, changed = cli._plan(args, argv)
        assert cfg == want and not set(RETIRED_FIELDS) & set(overrides) and changed == {}, argv


def test_wandb_refusals(tmp_path, capsys, monkeypatch):
    d = tmp_path / "run"
    monkeypatch.setitem(sys.modules, "wandb", None)  # `import wandb` fails as if absent
    assert cli.main(["--wandb", "--logdir", str(d)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "pip install 'esac-mjx[wandb]'" in err
    assert cli.main(["--wandb-project", "p", "--logdir", str(d)]) == 2
    assert "need --wandb" in capsys.readouterr().err and not d.exists()
    with pytest.raises(SystemExit) as e:
        cli.main(["--wandb", "--wandb-mode", "cloud"])
    assert e.value.code == 2 and "invalid choice: 'cloud'" in capsys.readouterr().err


def test_runlog_wandb_keys_and_steps(tmp_path, fake_wandb, capsys, monkeypatch):
    rec = _record(num_seeds=2, seed=4)
    run_dir = tmp_path / "r"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps(rec))
    log = runlog.RunLog(str(run_dir), num_seeds=2, seed=4, quiet=True, tensorboard=False,
                        plots=False, wandb={"project": "p", "mode": "offline"})
    rng = np.random.default_rng(0)
    for epoch, step in enumerate((32, 64)):
        log.log(step, {"epoch": epoch, "env_steps": step, "eval_return_mean": rng.normal(size=2),
                       "critic_loss": rng.normal(size=2), "alpha": 0.5, "diag_nan": np.nan,
                       "env_steps_per_s": 100.0 + epoch,
                       "nonfinite": ["q"]})
    log.finish("finished")
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r.kw["name"] for r in fake_wandb.runs] == ["r-seed_4", "r-seed_5"]
    for i, run in enumerate(fake_wandb.runs):
        assert {k: run.kw[k] for k in ("project", "mode", "dir", "group", "reinit")} == \
            {"project": "p", "mode": "offline", "dir": str(run_dir), "group": "r",
             "reinit": "create_new"}
        assert run.kw["config"] == {**rec["config"], **rec["cli"], "seed": 4 + i,
                                    "run_dir": str(run_dir)}
        mine = [r for r in rows if r["seed"] == 4 + i]
        assert run.logged == [(r["env_steps"], _scalars(r)) for r in mine]
        assert "diag_nan" not in run.logged[0][1] and "critic_loss" in run.logged[0][1]
        assert run.finished == 0
    broken = FakeWandb(fail=True)  # W&B failing never stops the run
    monkeypatch.setitem(sys.modules, "wandb", broken)
    one = tmp_path / "one"
    log = runlog.RunLog(str(one), num_seeds=1, quiet=True, tensorboard=False, plots=False,
                        wandb={"mode": "offline"})
    with pytest.warns(RuntimeWarning, match="W&B logging off"):
        log.log(8, {"epoch": 0, "env_steps": 8, "eval_return_mean": np.zeros(1)})
    log.finish("stopped with an error: x")
    assert len((one / "metrics.jsonl").read_text().splitlines()) == 1
    assert "W&B logging off" in capsys.readouterr().err


def test_new_run_from_config_file_with_wandb(tiny_run, tmp_path, fake_wandb, monkeypatch):
    """The one training here: tiny_run's config.json repeated with another seed (the same
    program, so the compilation cache serves it) and W&B on."""
    new = tmp_path / "again"
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT into the cwd
    assert cli.main(["--config", str(tiny_run / "config.json"), "--logdir", str(new), "--seed",
                     "3", "--quiet", "--no-render", "--no-checkpoint", "--wandb"]) == 0
    saved = json.loads((tiny_run / "config.json").read_text())
    rec = json.loads((new / "config.json").read_text())
    assert rec["config"] == saved["config"]
    rebuilt = presets.get(rec["cli"]["preset"], **rec["overrides"])  # as a --resume would
    assert resume.plain(dataclasses.asdict(rebuilt)) == saved["config"]
    assert rec["cli"] == {**saved["cli"], "seed": 3, "no_checkpoint": True}
    assert rec["from_config"] == str(tiny_run / "config.json") and rec["resumes"] == []
    rows = [json.loads(line) for line in (new / "metrics.jsonl").read_text().splitlines()]
    assert {r["seed"] for r in rows} == {3, 4, 5, 6} and not (new / "checkpoints").exists()
    assert len(fake_wandb.runs) == saved["cli"]["num_seeds"]
    for run, s in zip(fake_wandb.runs, (3, 4, 5, 6), strict=True):
        assert run.kw["mode"] == "offline" and run.kw["project"] == "esac-mjx"
        assert run.kw["dir"] == str(new) and run.kw["config"]["seed"] == s
        assert run.kw["config"]["hidden"] == saved["config"]["hidden"]
        assert run.logged == [(r["env_steps"], _scalars(r)) for r in rows if r["seed"] == s]
        assert run.finished == 0 and len(run.logged) == saved["cli"]["num_evals"]
