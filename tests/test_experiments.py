"""experiments/: the resumable sweep log, report tables and curves, parameter counting, and the
paper tables' transcription."""
from __future__ import annotations

import json
import math
import os
import re
import sys

import jax
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # repo root

from esac_mjx import presets  # noqa: E402
from esac_mjx.agent import Agent  # noqa: E402
from esac_mjx.networks import param_count  # noqa: E402
from esac_mjx.provenance import code_commit, device_name  # noqa: E402
from experiments import capacity, exploration_ablation, main_table, report, sweep  # noqa: E402

# The collapse test's independent arm at its sizes (one set of programs for every training here);
# buffer 128 >= the 64-state probe, so epoch rows carry the diagnostics too.
TINY = dict(hidden=(16, 16), critic_hidden=(16, 16), num_heads=3, denoise_steps=2, num_particles=4,
            num_mc=4, eval_candidates=4, batch_size=8, buffer_size=128, warmup_steps=8)
RUN = dict(num_timesteps=128, num_envs=4, episode_length=8, num_evals=2, num_eval_envs=10, seed=0)
GRID = {"presets": ["quick"], "envs": ["point_mass_jax"], "num_seeds": 2, "overrides": [TINY]}


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("sweep") / "results.jsonl")
    rows = sweep.run_sweep(GRID, out, **RUN)
    return out, rows


def lines(path):
    with open(path) as f:
        return [json.loads(x) for x in f if x.strip()]


def test_sweep_rows(swept):
    out, rows = swept
    assert lines(out) == rows
    assert not [r for r in rows if "error" in r], rows
    epochs = [r for r in rows if not r["final"]]
    finals = [r for r in rows if r["final"]]
    assert len(epochs) == 4 and len(finals) == 2
    assert (sorted((r["seed"], r["env_steps"]) for r in epochs)
            == [(0, 64), (0, 128), (1, 64), (1, 128)])
    assert sorted(r["seed"] for r in finals) == [0, 1]
    for r in rows:
        assert {"preset", "env", "overrides", "seed", "env_steps", "eval_return_mean",
                "wall_time_s", "num_timesteps", "device", "date"} <= set(r)
        assert r["preset"] == "quick" and r["env"] == "point_mass_jax" and r["num_timesteps"] == 128
        assert r["overrides"]["hidden"] == [16, 16]
        assert r["device"] == device_name() and r["commit"] == code_commit()
        assert math.isfinite(r["eval_return_mean"])
        assert r["eval_episode_length"] == RUN["episode_length"]  # point_mass only truncates
    for r in epochs:  # the training readings beside each evaluation
        assert {"train_alpha", "train_q_mean", "train_target_pessimism", "train_critic_loss",
                "train_weight_entropy",
                "train_candidate_std", "train_candidate_saturation",
                "train_episode_return", "train_episode_length"} <= set(r), sorted(r)
        assert r["train_episode_length"] == RUN["episode_length"]
    assert epochs[0]["train_alpha"] > 0
    last = {r["seed"]: r["eval_return_mean"] for r in epochs if r["env_steps"] == 128}
    assert {r["seed"]: r["eval_return_mean"] for r in finals} == last
    assert finals[0]["eval_return_mean"] != finals[1]["eval_return_mean"], "seeds must differ"


def test_sweep_resume_skips_finished_group(swept):
    out, _ = swept
    before = lines(out)
    assert sweep.run_sweep(GRID, out, **RUN) == []
    assert lines(out) == before


def test_sweep_group_cut_short_resumes_from_its_checkpoint(tmp_path):
    grid = {**GRID, "overrides": [TINY]}  # the swept group's programs, checkpointed
    run = {**RUN, "checkpoint_dir": str(tmp_path / "ck")}
    out = tmp_path / "r.jsonl"
    full = sweep.run_sweep(grid, str(out), **run)
    assert not [r for r in full if "error" in r], full
    epochs = [r for r in full if not r["final"]]
    assert all(math.isfinite(r["diag_head_cosine"])
               and math.isfinite(r["diag_critic_distance_ratio"])
               for r in epochs), epochs[0]
    (gdir,) = os.listdir(tmp_path / "ck")
    with open(tmp_path / "ck" / gdir / "group.json") as f:  # found by its overrides, not its name
        assert json.load(f)["overrides"]["buffer_size"] == 128
    ckpts = tmp_path / "ck" / gdir / "checkpoints"
    assert sorted(os.listdir(ckpts)) == ["1", "2"]
    # Cut after epoch 1: its checkpoint and rows are all that a killed run would have left.
    import shutil
    shutil.rmtree(ckpts / "2")
    out.write_text("".join(json.dumps(r) + "\n" for r in epochs if r["env_steps"] == 64))
    again = sweep.run_sweep(grid, str(out), **run)
    later = [r for r in full if r["env_steps"] == 128]
    assert [(r["seed"], r["final"]) for r in again] == [(r["seed"], r["final"]) for r in later]
    assert {r["run_id"] for r in again} == {full[0]["run_id"]}  # one curve across the cut
    np.testing.assert_allclose([r["eval_return_mean"] for r in again],
                               [r["eval_return_mean"] for r in later], rtol=1e-5)
    assert sweep.run_sweep(grid, str(out), **run) == []  # finished: skipped, not resumed
    # Killed after its last checkpoint but before its final rows: the final rows come back alone.
    out.write_text("".join(json.dumps(r) + "\n" for r in epochs))
    finals = sweep.run_sweep(grid, str(out), **run)
    assert [r["final"] for r in finals] == [True, True]
    np.testing.assert_allclose([r["eval_return_mean"] for r in finals],
                               [r["eval_return_mean"] for r in full if r["final"]], rtol=1e-5)
    # The collapse experiment takes this group as its independent arm (no run of its own).
    from experiments import collapse
    cdir = tmp_path / "collapse"
    cdir.mkdir()
    (cdir / "diag.jsonl").write_text(json.dumps({"mode": "shared", "seed": 0, "env_steps": 64})
                                     + "\n")
    assert collapse.main(["--plot-only", "--out-dir", str(cdir), "--independent-from", str(out),
                          str(tmp_path / "ck" / gdir)]) == 0
    got = lines(cdir / "diag.jsonl")
    assert (got[0]["mode"] == "shared"
            and [r["mode"] for r in got[1:]] == ["independent"] * len(epochs))
    assert [(r["seed"], r["env_steps"], r["diag_head_cosine"]) for r in got[1:]] == [
        (r["seed"], r["env_steps"], r["diag_head_cosine"]) for r in epochs]
    from esac_mjx import envs
    assert np.load(cdir / "cands_independent.npy").shape == (
        TINY["num_heads"], TINY["num_particles"], envs.env_dims(envs.make_env("point_mass_jax"))[1])
    assert (cdir / "pca.png").exists() and "independent (n=2)" in (cdir / "summary.md").read_text()


def test_report_table_and_curves(swept, tmp_path):
    out, _ = swept
    table = report.tables(out)
    assert "| method | point_mass_jax |" in table and "**" in table and " ± " in table
    label = sweep.label_of("quick", TINY)
    with_paper = report.tables(out, paper={"Q": {"point_mass_jax": (-3.03, 0.87)}},
                               paper_names={label: "Q"})
    assert "| Q (paper) | -3.03 ± 0.87 |" in with_paper
    paths = report.curves(out, str(tmp_path))
    assert paths == [str(tmp_path / "curves_point_mass_jax.png")]
    with open(paths[0], "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    # any per-epoch field: its curve is the mean over seeds at each step; absent: no figure
    rows = lines(out)
    assert report.curves(out, str(tmp_path), field="train_alpha") == [
        str(tmp_path / "train_alpha_point_mass_jax.png")]
    (pts,) = report._Collected(rows, "train_alpha").curve.values()
    last = [r["train_alpha"] for r in rows if not r["final"] and r["env_steps"] == 128]
    assert pts[-1][0] == 128 and pts[-1][1] == pytest.approx(sum(last) / len(last))
    assert report.curves(out, str(tmp_path), field="no_such_field") == []


def test_report_marks_best_and_missing():
    def row(label, env, seed, ret, final=True):
        return {"preset": label, "env": env, "overrides": {}, "label": label, "seed": seed,
                "env_steps": 10, "eval_return_mean": ret, "num_timesteps": 10, "num_envs": 1,
                "episode_length": 5, "run_id": label, "final": final}
    rows = [row("a", "x", 0, 1.0), row("a", "x", 1, 3.0), row("b", "x", 0, 5.0),
            row("b", "y", 0, -1.0)]
    t = report.tables(rows).splitlines()
    assert t[2] == "| a | 2.00 ± 1.00 | – |"
    assert t[3] == "| b | **5.00 ± 0.00** (n=1) | **-1.00 ± 0.00** (n=1) |"
    t = report.tables(rows + [row("a", "x", 2, 2.5)], per_seed=True).splitlines()
    assert t[2] == "| a | 2.17 ± 0.85 (seeds 0/1/2: 1.00 / 3.00 / 2.50) | – |"
    assert t[3] == ("| b | **5.00 ± 0.00** (n=1) (seed 0: 5.00) "
                    "| **-1.00 ± 0.00** (n=1) (seed 0: -1.00) |")


def _final_row(preset: str, overrides: dict, ret: float = 1.0) -> dict:
    """One seed's final Ant row, as a sweep writes it."""
    return {"preset": preset, "env": "ant", "overrides": overrides, "seed": 0, "env_steps": 10,
            "eval_return_mean": ret, "num_timesteps": 10, "num_envs": 20, "episode_length": 5,
            "run_id": str(overrides), "final": True}


def test_report_paper_row_ignores_schedule_and_default_overrides():
    # the paper's method, another method, another network
    rows = [_final_row("esac_flow", {"exploration": "tide", "updates_per_step": 4}),
            _final_row("esac_flow", {"exploration": "ucb"}),
            _final_row("sdac", {"hidden": [512, 512, 512]})]
    paper = {"ESAC (FM)": {"ant": (5646, 1001)}, "SDAC": {"ant": (798, 190)}}
    t = report.tables(rows, paper=paper, paper_names={"esac_flow": "ESAC (FM)", "sdac": "SDAC"})
    assert t.count("(paper)") == 1
    assert ("| esac_flow (exploration=tide updates_per_step=4) | **1.00 ± 0.00** |\n"
            "| ESAC (FM) (paper) |") in t
    assert (report.method_label("brax_sac", {"updates_per_step": 4})
            == "brax_sac (updates_per_step=4)")
    assert (report.method_label("esac_flow", {"updates_per_step": 4, "lr": 1e-3})
            == "esac_flow (lr=0.001)")


def test_parse_override():
    assert sweep.parse_override("hidden=512,512") == {"hidden": (512, 512)}
    assert sweep.parse_override("hidden=512,512,critic_hidden=512x512 lr=1e-3;num_heads=3") == {
        "hidden": (512, 512), "critic_hidden": (512, 512), "lr": 1e-3, "num_heads": 3}
    assert sweep.parse_override("") == {}
    with pytest.raises(ValueError, match="unknown config field"):
        sweep.parse_override("no_such_field=1")
    with pytest.raises(ValueError, match="num_heads"):
        sweep.parse_override("num_heads=two")


def test_table_clis_refuse_a_bad_override_before_training(tmp_path, capsys):
    out = tmp_path / "t.jsonl"
    for cli in (main_table, exploration_ablation):
        with pytest.raises(SystemExit):
            cli.main(["--envs", "point_mass_jax",
                      "--override", "updates_per_step=4 no_such_field=1",
                      "--out", str(out), "--num-timesteps", "64"])
        assert "unknown config field 'no_such_field'" in capsys.readouterr().err
    assert not out.exists()


def test_capacity_param_counts_match_an_init():
    cfg = presets.get("quick", hidden=(8, 8), critic_hidden=(12,))  # 3 heads, 3 critics
    st = jax.jit(Agent(cfg, 5, 3, 1).init)(jax.random.PRNGKey(0))
    direct = param_count(st.policy) + param_count(st.critic)
    c = capacity.param_counts(cfg, 5, 3)
    assert c["total"] == direct and c["actor"] == param_count(st.policy)


def test_capacity_groups():
    rows = capacity.methods(2)
    sdac = [o for p, o, n in rows if n.startswith("SDAC scaled")][0]
    assert sdac == {"hidden": (512, 512, 512)}  # actor only: critics keep the preset's width
    for p, o, _ in rows:
        presets.get(p, **o)
    assert all(n in capacity.PAPER_TABLE4 for n in capacity.PAPER_NAMES.values())


ENVS8 = {"ant", "halfcheetah", "hopper", "walker2d", "humanoid", "reacher", "pusher", "swimmer"}


def test_paper_tables_transcribed():
    """The transcriptions checked against each other and against what the paper's text says of
    them: Table 4's caption has its base (h=256) and ESAC rows reproduced from Table 1, and its
    prose quotes four of its cells."""
    t1, t4 = main_table.PAPER_TABLE1, capacity.PAPER_TABLE4
    assert t1["ESAC (FM)"]["ant"] == (5646, 1001) and t1["SAC"]["humanoid"] == (2945, 2415)
    assert len(t1) == 12 and set(main_table.PAPER_NAMES.values()) <= set(t1)
    for name, row in t1.items():
        assert set(row) == ENVS8, name
        assert all(std >= 0 for _, std in row.values()), name
    assert len(t4) == 6 and set(t4) == set(capacity.PAPER_PARAMS)
    from_t1 = {"SAC, h=256 (0.43M)": "SAC", "SDAC, h=256 (0.43M)": "SDAC",
               "ESAC (Diff.), K=5 (1.45M)": "ESAC (Diff)", "ESAC (FM), K=5 (1.45M)": "ESAC (FM)"}
    for name, row in t4.items():
        assert set(row) == set(capacity.ENVS), name
        if name in from_t1:
            assert row == {e: t1[from_t1[name]][e] for e in capacity.ENVS}, name
        # the approximate count in the row's name is PAPER_PARAMS's
        millions = float(re.search(r"\(([\d.]+)M\)", name)[1])
        assert millions * 1e6 == pytest.approx(capacity.PAPER_PARAMS[name]), name
    assert t4["SDAC scaled, h_pi=512 (0.84M)"]["ant"] == (719, 168)
    assert t4["SAC scaled, h=512 (1.64M)"]["ant"] == (4658, 940)


def test_paper_table3_transcribed_and_shown_under_our_rules():
    """Table 3 in the report, and the transcription against the paper's reading of it: TIDE
    matches or beats UCB and Thompson on Ant, Walker2d and Hopper with both backbones, while on
    Humanoid and HalfCheetah UCB edges out TIDE."""
    t3 = exploration_ablation.PAPER_TABLE3
    t = report.tables([_final_row("esac_flow", {"exploration": "tide", "updates_per_step": 4}, 2.0),
                       _final_row("esac_flow", {"exploration": "ucb"})],
                      paper=exploration_ablation.PAPER_TABLE3_ROWS,
                      paper_names=exploration_ablation.PAPER_NAMES)
    assert "| ESAC (FM), tide (paper) | 5733 |" in t and "| ESAC (FM), ucb (paper) | 4357 |" in t
    envs = ("ant", "walker2d", "hopper", "humanoid", "halfcheetah")
    assert set(t3) == {(e, b) for e in envs for b in ("diffusion", "flow")}
    assert exploration_ablation.RULES == ("thompson", "ucb", "tide")
    for (env, backbone), (thompson, ucb, tide) in t3.items():
        assert all(isinstance(v, int) and v > 0 for v in (thompson, ucb, tide)), (env, backbone)
        if env in ("ant", "walker2d", "hopper"):
            assert tide >= max(thompson, ucb), (env, backbone)
        else:
            assert ucb > tide, (env, backbone)
    assert t3[("ant", "flow")] == (4391, 4357, 5733) and t3[("halfcheetah", "flow")][2] == 10328


def test_resume_needs_every_seed_and_survives_a_torn_line(tmp_path):
    base = {"preset": "quick", "env": "point_mass_jax", "overrides": {"hidden": [16, 16]},
            "num_timesteps": 64, "num_envs": 2, "episode_length": 8}
    path = tmp_path / "r.jsonl"
    path.write_text(json.dumps({**base, "seed": 0, "final": True}) + "\n" + '{"preset": "qu')
    rows = sweep.read_rows(str(path))  # the torn last line is skipped
    done = sweep.finished_seeds(rows)
    assert done == {sweep.group_key({**base, "overrides": {"hidden": (16, 16)}}): {0}}
    sweep._Writer(str(path)).write([{**base, "seed": 1, "final": True}])
    assert [r["seed"] for r in sweep.read_rows(str(path))] == [0, 1]


def test_collapse_modes_in_separate_processes_share_one_out_dir(tmp_path):
    # The GPU recipe runs the two critic modes as two processes into one directory, then plots.
    from experiments import collapse
    # K = 3: at K = 2 the circular pairs (0,1), (1,0) are the shared pair, so the modes coincide.
    over = ["hidden=16,16", "critic_hidden=16,16", "num_heads=3", "denoise_steps=2",
            "num_particles=4", "num_mc=4", "eval_candidates=4", "batch_size=8", "buffer_size=128",
            "warmup_steps=8"]
    base = ["--env", "point_mass_jax", "--preset", "quick", "--num-timesteps", "128",
            "--num-seeds", "2", "--num-envs", "4", "--num-evals", "2", "--episode-length", "8",
            "--out-dir", str(tmp_path)]
    for o in over:
        base += ["--override", o]
    with pytest.raises(SystemExit, match="diag.jsonl"):
        collapse.main(base + ["--plot-only"])          # nothing run yet: a clear refusal
    with pytest.raises(SystemExit, match="both"):
        collapse.main(base + ["--modes", "shared,both"])
    ck = ["--checkpoint-dir", str(tmp_path / "ck")]
    collapse.main(base + ck + ["--modes", "shared"])
    assert (tmp_path / "curves.png").exists() and (tmp_path / "pca.png").exists()
    first = lines(tmp_path / "diag.jsonl")
    collapse.main(base + ck + ["--modes", "shared"])  # finished: skipped
    assert lines(tmp_path / "diag.jsonl") == first
    # Cut after epoch 1 (its checkpoint and rows left): the same command finishes epoch 2 alone,
    # the same rows as the uncut run.
    import shutil
    shutil.rmtree(tmp_path / "ck" / "shared" / "checkpoints" / "2")
    os.remove(tmp_path / "cands_shared.npy")
    (tmp_path / "diag.jsonl").write_text("".join(json.dumps(r) + "\n" for r in first
                                                 if r["env_steps"] == 64))
    collapse.main(base + ck + ["--modes", "shared"])
    again = lines(tmp_path / "diag.jsonl")
    assert ([(r["seed"], r["env_steps"]) for r in again]
            == [(r["seed"], r["env_steps"]) for r in first])
    np.testing.assert_allclose([r["diag_head_cosine"] for r in again],
                               [r["diag_head_cosine"] for r in first], rtol=1e-4)
    assert (tmp_path / "cands_shared.npy").exists()
    collapse.main(base + ["--modes", "independent"])
    rows = lines(tmp_path / "diag.jsonl")
    assert ({(r["mode"], r["seed"]) for r in rows}
            == {(m, s) for m in collapse.MODES for s in (0, 1)})
    # probe: 64 states
    assert all(math.isfinite(r["diag_head_cosine"]) for r in rows if r["env_steps"] >= 64)
    from esac_mjx import envs
    act_dim = envs.env_dims(envs.make_env("point_mass_jax"))[1]
    for m in collapse.MODES:
        c = np.load(tmp_path / f"cands_{m}.npy")
        assert c.shape == (3, 4, act_dim)  # K heads x N candidates x action dims
    final = {m: [r["diag_function_distance"] for r in rows
                 if r["mode"] == m and r["env_steps"] == 128]
             for m in collapse.MODES}
    assert final["shared"] != final["independent"]  # the mode reached the trainer
    table = (tmp_path / "summary.md").read_text().splitlines()
    assert [ln.split(" | ")[:2] for ln in table[2:]] == [
        ["| shared (n=2)", "64"], ["| shared (n=2)", "128"], ["| independent (n=2)", "64"],
        ["| independent (n=2)", "128"]]
    cos = np.mean([r["diag_head_cosine"] for r in rows
                   if r["mode"] == "independent" and r["env_steps"] == 128])
    assert table[-1].split(" | ")[3].startswith(f"{cos:.3g} ± ")
    os.remove(tmp_path / "pca.png")
    assert collapse.main(base + ["--plot-only"]) == 0 and (tmp_path / "pca.png").exists()
