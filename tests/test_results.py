"""The results pages say what their raw rows say: every raw file they name is in the repository,
and each campaign row's final return (mean ± std over seeds, each seed's value, the mean of the
last 10 evaluations) is recomputed from its rows file at the precision the page prints."""
from __future__ import annotations

import json
import pathlib
import re

import numpy as np
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PAGES = {"benchmarks": ROOT / "benchmarks" / "RESULTS.md",
         "experiments": ROOT / "experiments" / "RESULTS.md"}
NUM = r"-?\d+(?:\.\d+)?"


def _named_files(page: pathlib.Path) -> set[pathlib.Path]:
    """Every `data/...` file a page names in backticks: from the repository's root where the
    name starts at a top folder, else from the page's own folder."""
    text = page.read_text()
    names = re.findall(r"`((?:benchmarks/|experiments/)?data/[^`\s]+\.(?:jsonl|md|npy))`", text)
    out = set()
    for n in names:
        m = re.search(r"\{([^}]*)\}", n)   # a shell brace list: data/x_{a,b}.jsonl
        for part in m[1].split(",") if m else [None]:
            name = n if part is None else n[:m.start()] + part + n[m.end():]
            out.add((ROOT if name.startswith(("benchmarks/", "experiments/")) else page.parent)
                    / name)
    return out


@pytest.mark.parametrize("name", sorted(PAGES))
def test_every_raw_file_a_page_names_exists(name):
    files = _named_files(PAGES[name])
    assert files, f"{PAGES[name]} names no raw files"
    missing = sorted(str(f.relative_to(ROOT)) for f in files if not f.exists())
    assert not missing, missing


def _campaign_rows() -> list[tuple[str, str]]:
    """(value cell, raw file) of each 'Every measured figure' row of a campaign rows file."""
    text = PAGES["experiments"].read_text()
    out = []
    for line in text.splitlines():
        cols = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cols) == 6 and re.fullmatch(r"`data/\S+_campaign_cell\d+\S*\.jsonl`", cols[5]):
            out.append((cols[1], cols[5].strip("`")))
    return out


def _at(value: float, text: str) -> bool:
    """Whether `text` is `value` rounded as `text` is written."""
    places = len(text.split(".")[1]) if "." in text else 0
    return abs(value - float(text)) <= 0.5 * 10 ** -places + 1e-9


def _per_seed(path: pathlib.Path, last: int = 1) -> list[float]:
    """Each seed's mean over its last `last` evaluations; an evaluation a resumed run wrote
    again counts once (its last row)."""
    by_seed: dict[int, dict[int, float]] = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        by_seed.setdefault(r["seed"], {})[r["env_steps"]] = r["eval_return_mean"]
    return [float(np.mean([v for _, v in sorted(rows.items())[-last:]]))
            for _, rows in sorted(by_seed.items())]


def test_campaign_finals_are_their_rows():
    rows = _campaign_rows()
    assert len(rows) >= 10, rows
    for value, raw in rows:
        path = PAGES["experiments"].parent / raw
        m = re.match(rf"({NUM}) ± ({NUM}) \(seeds 0/1/2: ({NUM}) / ({NUM}) / ({NUM})\)", value)
        assert m, (raw, value)
        seeds = _per_seed(path)
        mean, std, *each = m.groups()
        assert len(seeds) == 3, (raw, seeds)
        got = [np.mean(seeds), np.std(seeds)] + seeds
        assert all(_at(g, t) for g, t in zip(got, [mean, std, *each])), (raw, value, got)
        tail = re.search(rf"mean of its last 10 evaluations[^;]*?({NUM}) ± ({NUM})", value)
        if tail:
            last10 = _per_seed(path, 10)
            assert _at(np.mean(last10), tail[1]) and _at(np.std(last10), tail[2]), (raw, last10)


def _tables(text: str) -> list[list[str]]:
    """The page's claims tables, each as its rows' lines (header and rule left out)."""
    out, cur = [], None
    for line in text.splitlines():
        if line.startswith("| claim | field | A | B | verdict |"):
            cur = []
            out.append(cur)
        elif cur is not None and line.startswith("|"):
            if not line.startswith("| ---"):
                cur.append(line.strip())
        else:
            cur = None
    return out


def test_the_claims_tables_are_what_the_claims_rule_prints_from_the_rows():
    """The last-evaluation table whole, and each row of the last-10 table (a selection),
    as `experiments.claims` computes them from experiments/data's campaign rows today."""
    from experiments import claims
    files = sorted((ROOT / "experiments" / "data").glob("*campaign*.jsonl"))
    rows = [r for f in files for r in claims.read_rows(str(f))]
    page = _tables(PAGES["experiments"].read_text())
    assert len(page) == 2, len(page)
    printed = [[x.strip() for x in claims.table(rows, claims.PROTOCOL["num_timesteps"], last)
                .splitlines()[2:]] for last in (1, 10)]
    assert page[0] == printed[0]
    assert page[1] and set(page[1]) <= set(printed[1]), sorted(set(page[1]) - set(printed[1]))


def _values(files: list[pathlib.Path], keys: tuple[str, ...]) -> list[float]:
    return [float(r[k]) for f in files for r in map(json.loads, f.read_text().splitlines())
            for k in keys if isinstance(r.get(k), (int, float))]


def test_the_at_a_glance_tables_quote_their_raw_rows():
    """Each ms and env-steps/s figure in a row of benchmarks/RESULTS.md's at-a-glance tables
    (the targets themselves, after '<=' or '>=', left out) is a value of one of the raw files
    that row names, at the precision it is printed."""
    page = PAGES["benchmarks"]
    glance = page.read_text().split("## At a glance", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in glance.splitlines()
            if line.startswith("| ") and re.search(r"`[^`]+\.jsonl`", line)]
    assert [r[:4] for r in rows if re.match(r"\| T\d: ", r)] == ["| T1", "| T2", "| T3", "| T4",
                                                                  "| T5"]
    checked = 0
    for line in rows:
        files = [page.parent / "data" / pathlib.Path(n).name
                 for n in re.findall(r"`([^`]+\.jsonl)`", line)]
        files = [f if f.exists() else ROOT / "experiments" / "data" / f.name for f in files]
        assert files and all(f.exists() for f in files), (line[:4], files)
        text = re.sub(r"[<>]= ?[\d.,]+ ?(ms|TFLOP/s|x)?", "", line)
        ms = _values(files, ("iteration_ms", "ms"))
        rates = _values(files, ("env_steps_per_s", "train_env_steps_per_s"))
        for t in re.findall(r"(\d+\.\d+) ms\b", text):
            assert any(_at(v, t) for v in ms), (line[:40], t)
            checked += 1
        for t in re.findall(r"\b(\d{1,3}(?:,\d{3})+)\b(?! bytes)", text):
            assert any(_at(v, t.replace(",", "")) for v in rates), (line[:40], t)
            checked += 1
    assert checked >= 10, checked


def test_the_method_by_env_table_repeats_checked_figures():
    """Every 'mean ± std (a / b / c)' of the at-a-glance method x env table is, with its seeds,
    a figure of the 'Every measured figure' table (whose campaign rows the test above
    recomputes from their raw files)."""
    text = PAGES["experiments"].read_text()
    glance = text.split("### Method x env", 1)[1].split("### Every measured figure", 1)[0]
    figures = {tuple(m) for m in re.findall(
        rf"({NUM}) ± ({NUM}) \(seeds 0/1/2: ({NUM}) / ({NUM}) / ({NUM})\)", text)}
    quoted = re.findall(rf"\**({NUM}) ± ({NUM})\**(?: at \d+k)? \(({NUM}) / ({NUM}) / ({NUM})\)",
                        glance)
    assert len(quoted) >= 8, quoted
    assert not [q for q in quoted if tuple(q) not in figures], [
        q for q in quoted if tuple(q) not in figures]


@pytest.mark.parametrize("name", sorted(PAGES))
def test_every_figure_a_page_shows_exists(name):
    page = PAGES[name]
    figures = set(re.findall(r"figures/[\w.-]+\.png", page.read_text()))
    assert figures
    assert not [f for f in sorted(figures) if not (page.parent / f).exists()]
