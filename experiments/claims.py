"""The paper's claims as comparisons of campaign cells, each given its verdict by the rows alone.

    python -m experiments.claims experiments/data/*campaign*.jsonl

A row belongs to a cell when its env, preset and overrides are that cell's under the campaign's
protocol (whatever its file is called). A cell's reading is, per seed, its field at that seed's
last evaluation (with `--last N`, the mean of its last N evaluations: a curve still climbing or
falling at the end reads less from its final point), the cell's mean and population std over
seeds beside it. The rule, for "A > B":
**holds** where mean_A - mean_B exceeds std_A + std_B, **does not hold** where mean_B - mean_A
does (the order is reversed), and **not separable** otherwise; for "A ~ B", holds where the gap
is within std_A + std_B; for "peak >= x" (one cell against a number the paper gives), a
seed's reading is its largest value over the run, and the claim holds where every seed's
reaches x, does not hold where none does. A claim whose cells have no rows, or fewer than two
seeds, is **not tested**. Where a claim names alternatives for a side (cell 1, or its kernel
twin cell 12), the first with rows stands for it.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass

from experiments.campaign import CELLS, PROTOCOL, cell_override
from experiments.sweep import jsonable, parse_override, read_rows

RETURN, COSINE, DELTA = ("eval_return_mean", "diag_head_cosine_state_mean",
                         "diag_delta_ratio")


@dataclass(frozen=True)
class Claim:
    text: str
    a: tuple[int, ...]  # cells standing for the left side, the first with rows used
    b: tuple[int, ...]
    field: str = RETURN
    kind: str = ">"  # ">", "~", or "peak>=" (side a's per-seed peak against `threshold`)
    threshold: float = 0.0


CLAIMS = (
    Claim("ESAC (FM) > SAC on Ant", (1, 12), (3,)),
    Claim("ESAC (FM) > SAC on Ant, at cell 20's values", (20,), (3,)),
    Claim("ESAC (FM) > SAC on Ant, weights at sharpness 50 through c alone", (29,), (3,)),
    Claim("ESAC (FM) > SDAC on Ant", (1, 12), (2,)),
    Claim("ESAC (FM) > SDAC on Ant, at cell 20's values", (20,), (2,)),
    Claim("ESAC (FM) > SDAC on Ant, both weights at sharpness 50 (c x reward_scale / alpha)",
          (29, 20), (30,)),
    Claim("ESAC (FM) > SAC on Hopper", (7,), (9,)),
    Claim("ESAC (FM) > SAC on Hopper, at cell 20's values", (28,), (9,)),
    Claim("ESAC (FM) > SDAC on Hopper", (7,), (8,)),
    Claim("ESAC (FM) > SAC on Hopper, weights at sharpness 50 through c alone", (34,), (9,)),
    Claim("ESAC (FM) > SDAC on Hopper, both weights at sharpness 50", (34,), (35,)),
    Claim("TIDE > UCB on Ant", (1,), (4,)),
    Claim("TIDE > UCB on Ant, at cell 20's values", (20,), (25,)),
    Claim("TIDE > Thompson on Ant", (1,), (5,)),
    Claim("TIDE > Thompson on Ant, at cell 20's values", (20,), (26,)),
    Claim("UCB ~ Thompson on Ant", (4,), (5,), kind="~"),
    Claim("UCB ~ Thompson on Ant, at cell 20's values", (25,), (26,), kind="~"),
    Claim("TIDE > UCB on Ant, weights at sharpness 50 through c alone", (29,), (31,)),
    Claim("TIDE > Thompson on Ant, weights at sharpness 50 through c alone", (29,), (32,)),
    Claim("UCB ~ Thompson on Ant, weights at sharpness 50 through c alone", (31,), (32,),
          kind="~"),
    Claim("a shared critic's heads agree more (head cosine) than independent critics'", (6,),
          (1,), field=COSINE),
    Claim("the same, at cell 20's values", (27,), (20,), field=COSINE),
    Claim("the same, weights at sharpness 50 through c alone", (33,), (29,), field=COSINE),
    # The remark after Prop. 1: "On Ant-v4, Δ_traj is up to 3x larger than Δ_0 during
    # mid-training" (the probe batch's Δ_traj / Δ_0).
    Claim("Δ_traj up to 3x Δ_0 during training, Ant", (1, 12), (), field=DELTA, kind="peak>=",
          threshold=3.0),
    Claim("the same, at cell 20's values", (20,), (), field=DELTA, kind="peak>=", threshold=3.0),
    Claim("the same, weights at sharpness 50 through c alone", (29,), (), field=DELTA,
          kind="peak>=", threshold=3.0),
)


def _overrides_key(ov: dict) -> str:
    """Overrides as one string; fast_path "off" dropped, as rows from before the campaign named
    it ran with that as the config's default."""
    kept = {k: v for k, v in ov.items() if not (k == "fast_path" and v == "off")}
    return json.dumps(jsonable(kept), sort_keys=True)


def cell_key(number: int) -> tuple[str, str, str]:
    """(env, preset, overrides as rows hold them) of a cell under the campaign's protocol."""
    c, ov = CELLS[number], parse_override(cell_override(number, PROTOCOL))
    return c.env, c.preset, _overrides_key(ov)


def row_key(row: dict) -> tuple[str, str, str]:
    return row["env"], row["preset"], _overrides_key(row.get("overrides") or {})


def reading(rows: list[dict], number: int, field: str,
            num_timesteps: int = PROTOCOL["num_timesteps"], last: int = 1,
            peak: bool = False) -> dict | None:
    """Cell `number`'s per-seed `field`, the mean of each seed's last `last` evaluations holding
    it (with `peak`, the largest over all of them), from its runs of `num_timesteps` env steps a
    seed, or None."""
    key = cell_key(number)
    by_seed: dict[int, dict[int, float]] = {}
    for r in rows:
        if (row_key(r) != key or r.get("seed") is None or field not in r
                or r.get("num_timesteps") != num_timesteps):
            continue
        by_seed.setdefault(r["seed"], {})[r["env_steps"]] = r[field]  # a resumed epoch: the later
    if not by_seed:
        return None
    tails = {s: sorted(by_seed[s])[-last:] if not peak else sorted(by_seed[s])
             for s in sorted(by_seed)}
    values = [max(by_seed[s][t] for t in ts) if peak else sum(by_seed[s][t] for t in ts) / len(ts)
              for s, ts in tails.items()]
    mean = sum(values) / len(values)
    std = (sum((v - mean) ** 2 for v in values) / len(values)) ** 0.5
    return {"cell": number, "values": values, "mean": mean, "std": std, "last": last, "peak": peak,
            "env_steps": min(ts[-1] for ts in tails.values()),
            "from_steps": min(ts[0] for ts in tails.values())}


def verdict(claim: Claim, a: dict | None, b: dict | None) -> str:
    if claim.kind == "peak>=":
        if a is None or len(a["values"]) < 2:
            return "not tested"
        reached = [v >= claim.threshold for v in a["values"]]
        return "holds" if all(reached) else "not separable" if any(reached) else "does not hold"
    if a is None or b is None or min(len(a["values"]), len(b["values"])) < 2:
        return "not tested"
    gap, spread = a["mean"] - b["mean"], a["std"] + b["std"]
    if claim.kind == "~":
        return "holds" if abs(gap) <= spread else "does not hold"
    if gap > spread:
        return "holds"
    return "does not hold" if -gap > spread else "not separable"


def _first(rows: list[dict], cells: tuple[int, ...], field: str, steps: int,
           last: int, peak: bool = False) -> dict | None:
    return next((x for n in cells
                 if (x := reading(rows, n, field, steps, last, peak)) is not None), None)


def _fmt(x: dict | None) -> str:
    if x is None:
        return "no rows"
    m = abs(x["mean"])
    d = 0 if m >= 100 else 1 if m >= 10 else 2 if m >= 1 else 3
    span = f"{x['from_steps'] // 1000}k-{x['env_steps'] // 1000}k"
    at = (f"peak over {span}" if x.get("peak") else f"at {x['env_steps'] // 1000}k"
          if x.get("last", 1) == 1 else f"mean of {span}")
    return (f"cell {x['cell']}: {x['mean']:.{d}f} ± {x['std']:.{d}f} "
            f"(n={len(x['values'])}, {at})")


def table(rows: list[dict], num_timesteps: int = PROTOCOL["num_timesteps"],
          last: int = 1) -> str:
    """The claims' markdown table: each side's reading (of its last `last` evaluations) and the
    verdict."""
    lines = ["| claim | field | A | B | verdict |", "| --- | --- | --- | --- | --- |"]
    for c in CLAIMS:
        peak = c.kind == "peak>="
        a, b = (_first(rows, cells, c.field, num_timesteps, last, peak) for cells in (c.a, c.b))
        b_text = f"{c.threshold:g} (the paper's)" if peak else _fmt(b)
        lines.append(f"| {c.text} | `{c.field}` | {_fmt(a)} | {b_text} | "
                     f"**{verdict(c, a, b)}** |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.claims", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("rows", nargs="+", help="campaign rows files (any names)")
    p.add_argument("--num-timesteps", type=int, default=PROTOCOL["num_timesteps"],
                   help="read the cells' runs of this many env steps a seed (300000)")
    p.add_argument("--last", type=int, default=1,
                   help="a seed's reading: the mean of its last this many evaluations (1)")
    args = p.parse_args(argv)
    if args.last < 1:
        print(f"claims: --last must be at least 1, got {args.last}", file=sys.stderr)
        return 2
    if missing := [path for path in args.rows if not os.path.isfile(path)]:
        print(f"claims: no such rows file: {missing[0]}", file=sys.stderr)
        return 2
    rows = [r for path in args.rows for r in read_rows(path)]
    if not rows:
        print("claims: no rows in the given files", file=sys.stderr)
        return 2
    print(table(rows, args.num_timesteps, args.last), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
