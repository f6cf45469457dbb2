"""experiments.campaign: each cell's command carries the protocol and the cell's own fields, rows
files are one per cell, and bad cell numbers are refused before anything runs."""
from __future__ import annotations

import os

import pytest

from experiments import campaign


def _flag(cmd: list[str], name: str) -> str:
    return cmd[cmd.index(name) + 1]


def test_cell_commands_carry_protocol_and_overrides(tmp_path):
    p = dict(campaign.PROTOCOL)
    names = {c.name for c in campaign.CELLS.values()}
    assert len(names) == len(campaign.CELLS) == 37          # every cell its own rows file
    cmd = campaign.cell_command(4, str(tmp_path), p, None, "")
    assert _flag(cmd, "--envs") == "ant" and _flag(cmd, "--presets") == "esac_flow"
    assert set(_flag(cmd, "--override").split()) == {"updates_per_step=4", "fast_path=off",
                                                     "exploration=ucb"}
    assert _flag(cmd, "--num-timesteps") == "300000" and _flag(cmd, "--num-seeds") == "3"
    assert _flag(cmd, "--num-envs") == "20" and _flag(cmd, "--num-eval-envs") == "10"
    assert _flag(cmd, "--num-evals") == "30"                # one evaluation every 10k env steps
    assert _flag(cmd, "--out") == campaign.rows_path(str(tmp_path), 4)
    assert _flag(cmd, "--out").endswith("cell04_ant_esac_flow_exploration-ucb.jsonl")
    p.update(num_timesteps=1000, eval_every=300)
    small = campaign.cell_command(9, str(tmp_path), p, "point_mass", "hidden=8,8")
    assert _flag(small, "--envs") == "point_mass" and _flag(small, "--presets") == "sac"
    assert _flag(small, "--num-evals") == "3"
    assert _flag(small, "--override").split() == ["updates_per_step=4", "fast_path=off",
                                                 "hidden=8,8"]


def test_every_cell_is_a_valid_config():
    """Each cell's preset and overrides, as its command passes them, make a config (a bad field
    would otherwise surface only when the cell starts on the GPU machine)."""
    from esac_mjx import presets
    from experiments.sweep import parse_override
    for n, c in campaign.CELLS.items():
        cmd = campaign.cell_command(n, "runs", dict(campaign.PROTOCOL), None, "")
        cfg = presets.get(c.preset, **parse_override(_flag(cmd, "--override")))
        assert cfg.updates_per_step == 4 and cfg.fast_path == "off", n  # the path named
        assert all(str(getattr(cfg, k)) == v for k, v in c.overrides.items()), (n, c.overrides)


@pytest.mark.parametrize("cells", ["0", str(max(campaign.CELLS) + 1), "1,x", ""])
def test_bad_cells_refused(cells, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        campaign.main(["run", "--cells", cells, "--dir", str(tmp_path / "c")])
    assert e.value.code == 2 and "--cells" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_report_draws_returns_training_readings_and_the_ensembles_collapse_figures(tmp_path,
                                                                                    monkeypatch):
    import json

    from experiments import report
    drawn: dict[str, set] = {}
    real = report.curves

    def spy(rows, out_dir, *, field="eval_return_mean", **kw):
        drawn[field] = {r["preset"] for r in rows}
        return real(rows, out_dir, field=field, **kw)
    monkeypatch.setattr(report, "curves", spy)

    def row(preset, over, seed, step, final=False):
        return {"preset": preset, "env": "ant", "overrides": over, "seed": seed,
                "env_steps": step, "eval_return_mean": 10.0 * seed + step / 1000,
                "num_timesteps": 20000, "num_envs": 20, "episode_length": 1000,
                "run_id": preset, "final": final, "train_alpha": 1.0 + seed,
                "diag_head_cosine": 0.5, "diag_function_distance": 0.7}
    rows = [row(p, o, s, t) for p, o in (("esac_flow", {"updates_per_step": 4}),
                                          ("sac", {"updates_per_step": 4}))
            for s in (0, 1) for t in (10000, 20000)]
    path = tmp_path / "rows.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert campaign.main(["report", str(path), "--out-dir", str(tmp_path / "rep")]) == 0
    made = set(os.listdir(tmp_path / "rep"))
    assert {"tables.md", "curves_ant.png", "train_alpha_ant.png", "diag_head_cosine_ant.png",
            "diag_function_distance_ant.png"} <= made
    assert "diag_param_distance_ant.png" not in made          # no row has it
    assert drawn["eval_return_mean"] == drawn["train_alpha"] == {"esac_flow", "sac"}
    assert drawn["diag_head_cosine"] == {"esac_flow"}            # one head has no spread
    assert [campaign._heads(r) for r in (rows[0], rows[-1])] == [5, 1]
    assert campaign._heads({"preset": "esac_flow", "overrides": {"num_heads": 3,
                                                                 "hidden": [64, 64]}}) == 3


def test_candidates_pass_over_a_gaussian_cell(tmp_path, monkeypatch, capsys):
    """A finished SAC cell: `run` starts `candidates` after it, which says there are none to
    save (one Gaussian head) and succeeds, writing nothing."""
    from esac_mjx import checkpoint, presets
    monkeypatch.setattr(campaign, "cell_group", lambda d, n: str(tmp_path))
    monkeypatch.setattr(checkpoint, "load_params", lambda path: (presets.get("sac"), {}, {}))
    assert campaign.main(["candidates", "--cells", "16", "--dir", str(tmp_path)]) == 0
    assert "cell 16: a Gaussian actor" in capsys.readouterr().out
    assert not os.path.exists(campaign.cands_path(str(tmp_path), 16))


def test_a_finished_cell_leaves_its_candidates_and_the_report_draws_their_pca(tmp_path):
    """Cell 1 at toy sizes on point_mass_jax: run trains it, then (its own process) saves seed 0's
    end-of-run K x N candidates from the cell's checkpoint; report --cands draws their PCA."""
    import numpy as np
    d = str(tmp_path / "c")
    small = ("hidden=8,8 critic_hidden=8,8 num_heads=2 denoise_steps=2 num_particles=3 num_mc=3 "
             "eval_candidates=3 batch_size=8 warmup_steps=40 tide_window=8")
    assert campaign.main(["run", "--cells", "1", "--dir", d, "--env-as", "point_mass_jax",
                          "--num-timesteps", "80", "--num-seeds", "1", "--num-envs", "4",
                          "--eval-every", "80", "--num-eval-envs", "2",
                          "--override", small]) == 0
    cands = np.load(campaign.cands_path(d, 1))
    assert cands.shape == (2, 3, 2) and np.all(np.abs(cands) <= 1)   # K x N x action dims
    assert campaign.cell_group(d, 1) is not None and campaign.cell_group(d, 6) is None
    assert campaign.main(["candidates", "--cells", "6", "--dir", d]) == 1   # never ran
    rows = campaign.rows_path(d, 1)
    assert campaign.main(["report", rows, "--out-dir", str(tmp_path / "rep"), "--cands",
                          os.path.join(d, "cands")]) == 0
    assert os.path.exists(tmp_path / "rep" / "pca.png")
