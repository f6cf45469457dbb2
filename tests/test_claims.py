"""experiments.claims: which rows a cell owns, its reading, and the verdict rule."""
import glob
import json
import os

import pytest

from experiments import claims
from experiments.sweep import read_rows

DATA = os.path.join(os.path.dirname(__file__), "..", "experiments", "data")


def _rows(cell: int, values: list[float], steps: int = 300_000, field: str = claims.RETURN,
          **extra) -> list[dict]:
    env, preset, ov = claims.cell_key(cell)  # matching real rows: the test below
    return [{"env": env, "preset": preset, "overrides": json.loads(ov), "seed": s,
             "env_steps": steps, "num_timesteps": 300_000, field: v, **extra}
            for s, v in enumerate(values)]


def test_a_cell_owns_the_rows_its_campaign_run_wrote():
    """Against rows the campaign wrote (files named otherwise): each cell finds its own."""
    for path, cell in (("*cell20_ant_esac_flow*", 20), ("*cell03_ant_sac*", 3),
                       ("*cell12_ant_esac_flow*", 12), ("*cell02_ant_sdac*", 2),
                       ("*cell24_ant_esac_flow*", 24), ("*cell30_ant_sdac*", 30),
                       ("*cell23_ant_esac_flow*", 23), ("*cell29_ant_esac_flow*", 29)):
        files = glob.glob(os.path.join(DATA, path + ".jsonl"))
        assert files, path
        for f in files:
            rows = read_rows(f)
            assert {claims.row_key(r) for r in rows if r.get("seed") is not None} == {
                claims.cell_key(cell)}, f
            assert claims.reading(rows, 21, claims.RETURN) is None   # not another cell's


def test_reading_takes_each_seeds_last_evaluation_of_the_protocol_run():
    early = _rows(20, [1.0, 2.0, 3.0], steps=100_000)
    late = _rows(20, [10.0, 20.0, 30.0])
    longer = [dict(r, num_timesteps=1_000_000, env_steps=1_000_000) for r in _rows(20, [99.] * 3)]
    x = claims.reading(late + early + longer, 20, claims.RETURN)
    assert x["values"] == [10.0, 20.0, 30.0] and x["env_steps"] == 300_000
    assert x["mean"] == pytest.approx(20.0) and x["std"] == pytest.approx((200 / 3) ** 0.5)
    assert claims.reading(longer, 20, claims.RETURN, 1_000_000)["values"] == [99.0] * 3
    # a diagnostic is read where it is present (final rows carry none)
    cos = _rows(20, [0.5, 0.7], steps=290_000, field=claims.COSINE)
    final = _rows(20, [700.0, 710.0], final=True)
    assert claims.reading(cos + final, 20, claims.COSINE)["values"] == [0.5, 0.7]


def test_the_verdict_rule():
    r = lambda *v: {"values": list(v), "mean": sum(v) / len(v),
                    "std": (sum((x - sum(v) / len(v)) ** 2 for x in v) / len(v)) ** 0.5}
    gt, eq = claims.Claim("a > b", (1,), (3,)), claims.Claim("a ~ b", (4,), (5,), kind="~")
    assert claims.verdict(gt, r(10, 12), r(1, 3)) == "holds"            # gap 9 > stds 2
    assert claims.verdict(gt, r(1, 3), r(10, 12)) == "does not hold"
    assert claims.verdict(gt, r(5, 9), r(4, 6)) == "not separable"      # gap 2 <= 3
    assert claims.verdict(eq, r(5, 9), r(4, 6)) == "holds"
    assert claims.verdict(eq, r(10, 12), r(1, 3)) == "does not hold"
    assert claims.verdict(gt, r(10), r(1, 3)) == "not tested"           # one seed
    assert claims.verdict(gt, None, r(1, 3)) == "not tested"


def test_the_table_uses_the_first_side_with_rows():
    rows = _rows(12, [17.0, 18.0, 19.0]) + _rows(3, [700.0, 760.0, 820.0])
    line = next(s for s in claims.table(rows).splitlines() if s.startswith("| ESAC (FM) > SAC "
                                                                           "on Ant |"))
    assert "cell 12: 18.0 ± 0.8 (n=3, at 300k)" in line and "**does not hold**" in line
    rows += _rows(1, [900.0, 1000.0, 1100.0])                           # cell 1 now stands
    line = next(s for s in claims.table(rows).splitlines() if s.startswith("| ESAC (FM) > SAC "
                                                                           "on Ant |"))
    assert "cell 1: 1000 ± 82" in line and "**holds**" in line
    assert claims.table([]).count("**not tested**") == len(claims.CLAIMS)


def test_every_claim_names_real_cells():
    for c in claims.CLAIMS:
        assert all(n in claims.CELLS for n in c.a + c.b) and c.kind in (">", "~", "peak>="), c
        assert (c.b == ()) == (c.kind == "peak>="), c          # a peak claim has one side
        envs = {claims.CELLS[n].env for n in c.a + c.b}
        assert len(envs) == 1, c                                        # one env a claim


def test_the_command_refuses_a_missing_or_empty_rows_file(tmp_path, capsys):
    assert claims.main([str(tmp_path / "nope.jsonl")]) == 2
    assert "no such rows file: " in capsys.readouterr().err
    (tmp_path / "empty.jsonl").write_text("")
    assert claims.main([str(tmp_path / "empty.jsonl")]) == 2
    assert "no rows" in capsys.readouterr().err
    rows = tmp_path / "rows.jsonl"
    rows.write_text("\n".join(json.dumps(r) for r in _rows(20, [700.0, 800.0])) + "\n")
    assert claims.main([str(rows)]) == 0
    assert "cell 20: 750 ± 50 (n=2, at 300k)" in capsys.readouterr().out


def test_fast_path_off_is_the_key_of_rows_that_do_not_name_it():
    """The campaign names fast_path=off; rows from before it did ran with that default."""
    named = _rows(20, [1.0, 2.0])
    assert named[0]["overrides"].get("fast_path") in (None, "off")
    unnamed = [dict(r, overrides={k: v for k, v in r["overrides"].items() if k != "fast_path"})
               for r in named]
    explicit = [dict(r, overrides={**r["overrides"], "fast_path": "off"}) for r in named]
    auto = [dict(r, overrides={**r["overrides"], "fast_path": "auto"}) for r in named]
    assert claims.reading(unnamed, 20, claims.RETURN)["values"] == [1.0, 2.0]
    assert claims.reading(explicit, 20, claims.RETURN)["values"] == [1.0, 2.0]
    assert claims.reading(auto, 20, claims.RETURN) is None     # another path: not cell 20's


def test_a_reading_of_the_last_evaluations_averages_each_seeds_tail():
    rows = [r for steps, vals in ((280_000, [1.0, 5.0]), (290_000, [3.0, 7.0]),
                                  (300_000, [11.0, 9.0])) for r in _rows(20, vals, steps=steps)]
    x = claims.reading(rows, 20, claims.RETURN, last=2)
    assert x["values"] == [7.0, 8.0] and (x["from_steps"], x["env_steps"]) == (290_000, 300_000)
    assert claims.reading(rows, 20, claims.RETURN, last=10)["values"] == [5.0, 7.0]   # all three
    assert claims.reading(rows, 20, claims.RETURN)["values"] == [11.0, 9.0]
    # a resumed epoch's second row replaces the first, not counted twice
    again = _rows(20, [100.0, 100.0], steps=300_000)
    assert claims.reading(rows + again, 20, claims.RETURN, last=2)["values"] == [51.5, 53.5]
    line = next(s for s in claims.table(rows, last=2).splitlines() if "at cell 20's values |"
                in s and "SAC" in s)
    assert "cell 20: 7.50 ± 0.50 (n=2, mean of 290k-300k)" in line


def test_the_claims_cli_refuses_a_bad_window(tmp_path, capsys):
    path = tmp_path / "rows.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in _rows(20, [1.0, 2.0])))
    assert claims.main([str(path), "--last", "0"]) == 2
    assert "--last must be at least 1, got 0" in capsys.readouterr().err


def test_a_peak_claim_reads_each_seeds_largest_value_against_the_papers_number():
    rows = [r for steps, vals in ((40_000, [1.0, 3.5, 1.0]), (150_000, [3.2, 1.2, 2.0]),
                                  (300_000, [0.9, 0.8, 0.7])) for r in _rows(
        20, vals, steps=steps, field=claims.DELTA)]
    x = claims.reading(rows, 20, claims.DELTA, peak=True)
    assert x["values"] == [3.2, 3.5, 2.0] and (x["from_steps"], x["env_steps"]) == (40_000,
                                                                                     300_000)
    peak = next(c for c in claims.CLAIMS if c.kind == "peak>=" and c.a == (20,))
    assert peak.threshold == 3.0 and peak.b == ()
    assert claims.verdict(peak, x, None) == "not separable"          # two seeds of three reach 3
    assert claims.verdict(peak, dict(x, values=[3.0, 4.0]), None) == "holds"
    assert claims.verdict(peak, dict(x, values=[2.9, 1.0]), None) == "does not hold"
    assert claims.verdict(peak, dict(x, values=[5.0]), None) == "not tested"
    line = next(s for s in claims.table(rows).splitlines()
                if s.startswith("| the same, at cell 20's values | `diag_delta_ratio`"))
    assert "peak over 40k-300k" in line and "3 (the paper's)" in line and "not separable" in line
