r"""The paper's comparisons as numbered cells at one budget, run one after another and resumable.

    python -m experiments.campaign list
    python -m experiments.campaign run --cells 1,3 --dir runs/campaign --seconds 580
    python -m experiments.campaign report runs/campaign/rows/*.jsonl --out-dir report/ \
        --cands runs/campaign/cands

`report` also gives each of the paper's claims its verdict from the rows (experiments.claims).

Protocol (every cell): 300k env steps per seed, seeds 0-2 vmapped in one program, the preset's
paper settings, 20 envs x 4 updates per vectorised step (the paper's one update per 5 env steps
with a quarter of its sequential acting steps), an evaluation every 10k env steps on 10 episodes.

`run` trains the cells in the order given, each as a `experiments.main_table` process whose
checkpoints live under DIR/ck: running the same command again continues every cell from its last
finished epoch, so a budget longer than one process's limit is spread over several calls on the
same machine. At `--seconds` the running cell gets SIGINT (its last finished epoch's checkpoint
stays) and nothing later starts. Each cell's rows (one per seed per evaluation, with the diag_*
diagnostics once learning has started) go to DIR/rows/cellNN_<env>_<name>.jsonl, its log to
DIR/logs/; when a cell finishes, seed 0's end-of-run K x N candidates in one fixed state go to
DIR/cands/ (small, unlike the checkpoint), and `report --cands DIR/cands` draws their PCA.
"""
from __future__ import annotations

import argparse
import functools
import glob
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

# fast_path "off": each cell names its execution path field by field (the kernel cells their
# levers), so no change of the config's default can move a cell's rows onto another path.
PROTOCOL = {"num_timesteps": 300_000, "num_seeds": 3, "num_envs": 20, "updates_per_step": 4,
            "eval_every": 10_000, "num_eval_envs": 10, "fast_path": "off"}


@dataclass(frozen=True)
class Cell:
    env: str
    preset: str
    overrides: dict[str, str] = field(default_factory=dict)
    reference: str = ""

    @property
    def name(self) -> str:
        extra = "_".join(f"{k}-{v}" for k, v in self.overrides.items())
        return f"{self.env}_{self.preset}" + (f"_{extra}" if extra else "")


# The Mosaic sampling kernel with approximate-math Mish (bf16): a 300k Ant cell took ~11 minutes
# on an H200; at the paper protocol the plain XLA path is 2.43x slower (H100).
KERNEL = {"precision": "bf16", "fused_sampling": "True", "fused_kernel": "mosaic_approx"}
# The quick preset's reward scale, initial temperature and weight temperature in place of the
# spec's 0.2, 5 and 5: with them ESAC (FM) learned on Ant (cell 20), with the spec's its weights
# stayed flat and its returns fell (cell 12). Cells 23-28 rerun the comparisons at these values.
LEARNS = {"reward_scale": "1.0", "init_alpha": "1.0", "weight_temperature": "50.0"}
FASTEST = {**KERNEL, "fused_chain": "True", "fused_critic": "True"}

CELLS: dict[int, Cell] = {
    1: Cell("ant", "esac_flow", {}, "Table 1, Table 3; the collapse experiment's independent arm"),
    2: Cell("ant", "sdac", {}, "Table 1"),
    3: Cell("ant", "sac", {}, "Table 1"),
    4: Cell("ant", "esac_flow", {"exploration": "ucb"}, "Table 3"),
    5: Cell("ant", "esac_flow", {"exploration": "thompson"}, "Table 3"),
    6: Cell("ant", "esac_flow", {"critic_mode": "shared"}, "collapse arm, Fig. 2 / 4 / 7"),
    7: Cell("hopper", "esac_flow", {}, "Table 1"),
    8: Cell("hopper", "sdac", {}, "Table 1"),
    9: Cell("hopper", "sac", {}, "Table 1"),
    10: Cell("ant", "esac_flow", {"policy_candidates": "reverse"}, "the SDAC code's cheaper loss"),
    11: Cell("ant", "esac_diffusion", {}, "Table 1, diffusion row"),
    # A speed lever becomes the default only after its learning curve matches the old default's
    # (cell 1) at the paper's sizes: this is that run for the fastest one, the Mosaic sampling
    # kernel with approximate-math Mish.
    12: Cell("ant", "esac_flow", KERNEL, "the Mosaic kernel's parity with cell 1"),
    # SDAC with the reference code's candidates: where a K = 1 self-fit on the policy's own
    # samples loses its spread, Q's pull on it vanishes and it can drift to the action bounds;
    # candidates inverted from one noised point keep a spread set by the noise level (cell 2).
    13: Cell("ant", "sdac", {"policy_candidates": "reverse"}, "cell 2 with the SDAC code's loss"),
    14: Cell("walker2d", "esac_flow", {}, "Table 1"),
    15: Cell("walker2d", "sdac", {}, "Table 1"),
    16: Cell("walker2d", "sac", {}, "Table 1"),
    # Cell 12's policy-loss weights stayed uniform over the candidates (entropy log 64) while its
    # exploration noise was 0.1 alpha from alpha = 5 and its Q fell below zero. Two readings of
    # why, each one field off cell 12 (the kernel does not flatten them: the plain path's 75k
    # run had the same weights): less noise from the start, and Q on a 5x larger scale.
    17: Cell("ant", "esac_flow", {**KERNEL, "init_alpha": "1.0"},
             "cell 12 with alpha from its equilibrium (noise std 0.1, not 0.5)"),
    18: Cell("ant", "esac_flow", {**KERNEL, "reward_scale": "1.0"},
             "cell 12 with unscaled rewards: 5x the Q spread the weights see"),
    # The weights' temperature alone (c = 50 kept the quick preset's heads from drifting on
    # point_mass, where c = 5 left its weights flat too), and the quick preset's three changes.
    19: Cell("ant", "esac_flow", {**KERNEL, "weight_temperature": "50.0"},
             "cell 12 with c = 50: 10x sharper weights"),
    20: Cell("ant", "esac_flow", {**KERNEL, **LEARNS},
             "cell 12 with cells 17-19's three changes (the quick preset's)"),
    # Cell 12's Q fell as its critics drifted apart; the TD target's min over a random pair of
    # them sits below their mean by about their spread. One critic's Q' instead of a min.
    21: Cell("ant", "esac_flow", {**KERNEL, "redq_subset": "1"},
             "cell 12 with a one-critic TD target: no min to pull Q down"),
    # The fastest measured path (the whole-chain kernel and the fused critic reads on top of
    # cell 12's): its learning-curve parity with cell 1 decides whether it can be the default.
    22: Cell("ant", "esac_flow", FASTEST, "the fastest path's parity with cell 1"),
    # At values where ESAC learns, a speed lever's parity is a sharper test (two curves that
    # climb, not two that fall), and the paper's ablations have something to separate.
    23: Cell("ant", "esac_flow", LEARNS, "cell 20 on the plain XLA path (tf32): the parity"),
    24: Cell("ant", "esac_flow", {**FASTEST, **LEARNS},
             "cell 20 on the fastest path: its parity with cell 23"),
    25: Cell("ant", "esac_flow", {**KERNEL, **LEARNS, "exploration": "ucb"},
             "Table 3 at cell 20's values"),
    26: Cell("ant", "esac_flow", {**KERNEL, **LEARNS, "exploration": "thompson"},
             "Table 3 at cell 20's values"),
    27: Cell("ant", "esac_flow", {**KERNEL, **LEARNS, "critic_mode": "shared"},
             "the collapse arm at cell 20's values, Fig. 2 / 4 / 7"),
    28: Cell("hopper", "esac_flow", {**KERNEL, **LEARNS}, "Table 1 at cell 20's values"),
    # The weights see softmax(c q / alpha), q on the scale of reward_scale r: c = 1250 with the
    # spec's reward scale and alpha gives cell 20's c reward_scale / alpha (50) at the start
    # while keeping the spec's noise (0.1 alpha from 5); on point_mass it matched cell 20's values.
    29: Cell("ant", "esac_flow", {**KERNEL, "weight_temperature": "1250.0"},
             "cell 12 with cell 20's weight sharpness through c alone"),
    30: Cell("ant", "sdac", {"weight_temperature": "1250.0"},
             "cell 2 with the same sharpness (SDAC's weights were flat too on point_mass)"),
    # The comparisons again at cell 29's values: the spec's with c = 1250 alone, one field off
    # it (cells 23-28 change three), where cell 29 learned (cell 12, the spec's c, fell).
    31: Cell("ant", "esac_flow", {**KERNEL, "weight_temperature": "1250.0", "exploration": "ucb"},
             "Table 3 at cell 29's values"),
    32: Cell("ant", "esac_flow", {**KERNEL, "weight_temperature": "1250.0",
                                  "exploration": "thompson"}, "Table 3 at cell 29's values"),
    33: Cell("ant", "esac_flow", {**KERNEL, "weight_temperature": "1250.0",
                                  "critic_mode": "shared"},
             "the collapse arm at cell 29's values, Fig. 2 / 4 / 7"),
    34: Cell("hopper", "esac_flow", {**KERNEL, "weight_temperature": "1250.0"},
             "Table 1 at cell 29's values"),
    35: Cell("hopper", "sdac", {"weight_temperature": "1250.0"},
             "Table 1: cell 8 at cell 30's sharpness"),
    # bf16 hidden activations in the XLA parts beside the kernels (the policy loss's fit above
    # all): a departure, so before it can be a default its learning curve must match cell 24's.
    36: Cell("ant", "esac_flow", {**FASTEST, **LEARNS, "precision": "bf16_act"},
             "cell 24 with bf16_act: its parity with cell 24"),
    # the closed-form Mish gradient (the same function up to float rounding): its learning-curve
    # check against cell 24 before it becomes a default
    37: Cell("ant", "esac_flow", {**FASTEST, **LEARNS, "mish_grad": "closed_form"},
             "cell 24 with the closed-form Mish gradient"),
}


def rows_path(run_dir: str, number: int) -> str:
    return os.path.join(run_dir, "rows", f"cell{number:02d}_{CELLS[number].name}.jsonl")


def cell_override(number: int, p: dict) -> str:
    """The --override text of one cell under protocol `p` (its fields after the protocol's)."""
    fields = {"updates_per_step": str(p["updates_per_step"]), "fast_path": p["fast_path"],
              **CELLS[number].overrides}
    return " ".join(f"{k}={v}" for k, v in fields.items())


def cell_command(number: int, run_dir: str, p: dict, env_as: str | None, extra: str) -> list[str]:
    """The main_table command line of one cell under protocol `p`."""
    c = CELLS[number]
    override = cell_override(number, p) + (f" {extra}" if extra else "")
    return [sys.executable, "-m", "experiments.main_table", "--envs", env_as or c.env,
            "--presets", c.preset, "--override", override,
            "--num-timesteps", str(p["num_timesteps"]), "--num-seeds", str(p["num_seeds"]),
            "--num-envs", str(p["num_envs"]),
            "--num-evals", str(max(1, p["num_timesteps"] // p["eval_every"])),
            "--num-eval-envs", str(p["num_eval_envs"]),
            "--checkpoint-dir", os.path.join(run_dir, "ck"), "--out", rows_path(run_dir, number)]


def _parse_cells(text: str) -> list[int]:
    try:
        cells = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        cells = []
    bad = [c for c in cells if c not in CELLS]
    if not cells or bad:
        raise argparse.ArgumentTypeError(f"--cells {text!r}: choose from {sorted(CELLS)} "
                                         "(comma-separated)")
    return cells


def _run_one(cmd: list[str], log: str, deadline: float) -> str:
    """Run until it ends or `deadline`; at the deadline SIGINT, then SIGKILL 60 s later."""
    with open(log, "a") as fh:
        fh.write(f"\n$ {' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT)
        try:
            rc = proc.wait(timeout=max(deadline - time.time(), 1))
            return "finished" if rc == 0 else f"exit {rc}"
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            return "stopped at the time limit"


def run(args: argparse.Namespace) -> int:
    p = {**PROTOCOL, **{k: v for k, v in vars(args).items() if k in PROTOCOL and v is not None}}
    os.makedirs(os.path.join(args.dir, "rows"), exist_ok=True)
    os.makedirs(os.path.join(args.dir, "logs"), exist_ok=True)
    deadline = time.time() + args.seconds
    status = 0
    for n in args.cells:
        if time.time() > deadline - 30:
            print(f"cell {n}: not started (time limit)")
            status = 1
            continue
        t0 = time.time()
        cmd = cell_command(n, args.dir, p, args.env_as, args.override)
        log = os.path.join(args.dir, "logs", f"cell{n:02d}_{CELLS[n].name}.log")
        outcome = _run_one(cmd, log, deadline)
        print(f"cell {n} ({CELLS[n].name}): {outcome} after {time.time() - t0:.0f} s", flush=True)
        if outcome == "finished" and not os.path.exists(cands_path(args.dir, n)):
            # its own process: this one holds no accelerator memory the next cell needs
            env_as = ["--env-as", args.env_as] if args.env_as else []
            subprocess.run([sys.executable, "-m", "experiments.campaign", "candidates", "--cells",
                            str(n), "--dir", args.dir, *env_as], check=False)
        status = status or int(outcome != "finished")
    return status


def _mode(number: int) -> str:  # the mode name a cell's candidates are saved under
    return f"cell{number:02d}"


def cands_dir(run_dir: str) -> str:
    """Where a run's finished cells' candidates go (`report --cands` reads it)."""
    return os.path.join(run_dir, "cands")


def cands_path(run_dir: str, number: int) -> str:
    from experiments.collapse import cands_file
    return cands_file(cands_dir(run_dir), _mode(number))


def cell_group(run_dir: str, number: int) -> str | None:
    """A cell's checkpoint group under DIR/ck: the one whose run_id its rows carry."""
    from experiments.sweep import read_rows
    if not os.path.exists(rows_path(run_dir, number)):
        return None
    ids = {r.get("run_id") for r in read_rows(rows_path(run_dir, number))}
    for id_file in sorted(glob.glob(os.path.join(run_dir, "ck", "*", "run_id"))):
        with open(id_file) as fh:
            if fh.read().strip() in ids:
                return os.path.dirname(id_file)
    return None


def candidates(args: argparse.Namespace) -> int:
    """DIR/cands/cands_cellNN.npy: seed 0's end-of-run K x N candidates of each cell in one
    fixed probe state (collapse.save_candidates: the same state and key for every cell), for
    the collapse figures' PCA; the replay buffer need not come back from the machine."""
    from esac_mjx import envs
    from esac_mjx.checkpoint import load_params
    from experiments.collapse import save_candidates
    status = 0
    for n in args.cells:
        group = cell_group(args.dir, n)
        if group is None:
            print(f"cell {n}: no checkpoint of its run under {args.dir}/ck", file=sys.stderr)
            status = 1
            continue
        cfg, _, params = load_params(os.path.join(group, "checkpoints"))
        if cfg.backbone == "gaussian":  # SAC's one Gaussian head has no K x N candidates
            print(f"cell {n}: a Gaussian actor, no candidates to save")
            continue
        path = save_candidates(cands_dir(args.dir), _mode(n),
                               envs.make_env(args.env_as or CELLS[n].env), cfg, params)
        print(f"cell {n}: {path}")
    return status


COLLAPSE_FIELDS = ("diag_head_cosine", "diag_head_cosine_state_mean", "diag_function_distance",
                   "diag_param_distance", "diag_critic_distance_ratio", "diag_delta_ratio")


def _heads(row: dict) -> int:
    """num_heads of a row's preset with its overrides (one config per distinct pair)."""
    return _heads_of(row["preset"], json.dumps(row.get("overrides") or {}, sort_keys=True))


@functools.cache
def _heads_of(preset: str, overrides_json: str) -> int:
    from esac_mjx import presets
    from experiments.sweep import config_overrides
    return presets.get(preset, **config_overrides(json.loads(overrides_json))).num_heads


def report(args: argparse.Namespace) -> int:
    from experiments import main_table
    from experiments import report as rep
    from experiments.sweep import TRAIN_FIELDS, read_rows, train_key

    rows = [r for path in args.rows for r in read_rows(path)]
    if not rows:
        print("campaign report: no rows in the given files", file=sys.stderr)
        return 2
    from experiments import claims
    text = rep.tables(rows, paper=main_table.PAPER_TABLE1, paper_names=main_table.PAPER_NAMES,
                      per_seed=True)
    # the final evaluation's verdicts, then those of each seed's last 10 (its last 90k env steps)
    verdicts = (claims.table(rows) + "\nEach seed's mean over its last 10 evaluations:\n\n"
                + claims.table(rows, last=10))
    if args.out_dir:
        os.makedirs(args.out_dir, exist_ok=True)
        with open(os.path.join(args.out_dir, "tables.md"), "w") as fh:
            fh.write(text)
        with open(os.path.join(args.out_dir, "claims.md"), "w") as fh:
            fh.write(verdicts)
        rep.curves(rows, args.out_dir)
        # not the losses: their scale moves with the temperature and Q's, so their curves mislead
        for name in (f for f in TRAIN_FIELDS if not f.endswith("_loss")):
            rep.curves(rows, args.out_dir, field=train_key(name))
        rep.curves(rows, args.out_dir, field="eval_episode_length")
        # The collapse diagnostics (Fig. 2 / 4 / 7), for the ensembles: one head has no spread.
        ensembles = [r for r in rows if "error" not in r and _heads(r) > 1]
        for name in COLLAPSE_FIELDS:
            rep.curves(ensembles, args.out_dir, field=name)
        if args.cands:
            _pca(args.cands, args.out_dir)
    print(text + "\n" + verdicts, end="")
    return 0


def _pca(cands_dir: str, out_dir: str) -> None:
    """pca.png: one panel per ensemble cell found in cands_dir (one head has no spread)."""
    import numpy as np

    from experiments.collapse import cands_file, pca_plot
    cands = {}
    for n in CELLS:
        path = cands_file(cands_dir, _mode(n))
        if os.path.exists(path) and (a := np.load(path)).shape[0] > 1:
            cands[f"cell {n}"] = a
    if cands:
        pca_plot(cands, os.path.join(out_dir, "pca.png"))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.campaign", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                allow_abbrev=False)
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="print the cells")
    r = sub.add_parser("run", help="train cells (resumable)", allow_abbrev=False)
    r.add_argument("--cells", type=_parse_cells, required=True, help="e.g. 1,3")
    r.add_argument("--dir", required=True, help="rows, logs and checkpoints go here")
    r.add_argument("--seconds", type=float, default=1e9, help="stop everything after this long")
    r.add_argument("--num-timesteps", type=int, default=None, help="env steps per seed (300000)")
    r.add_argument("--num-seeds", type=int, default=None, help="seeds in one program (3)")
    r.add_argument("--num-envs", type=int, default=None, help="envs per seed (20)")
    r.add_argument("--eval-every", type=int, default=None, help="env steps between evaluations")
    r.add_argument("--num-eval-envs", type=int, default=None, help="episodes per evaluation (10)")
    r.add_argument("--env-as", default=None, help="run every cell on this env (a smoke test)")
    r.add_argument("--override", default="", help="extra KEY=VALUE fields for every cell")
    c = sub.add_parser("candidates", help="finished cells' end-of-run candidates (run does it)")
    c.add_argument("--cells", type=_parse_cells, required=True)
    c.add_argument("--dir", required=True)
    c.add_argument("--env-as", default=None)
    g = sub.add_parser("report", help="table and curves of rows files")
    g.add_argument("rows", nargs="+")
    g.add_argument("--out-dir", default=None)
    g.add_argument("--cands", default=None,
                   help="a run's cands/ directory: the PCA of each ensemble cell's candidates")
    args = p.parse_args(argv)
    if args.command == "list":
        for n, c in CELLS.items():
            print(f"{n:2d}  {c.name:40s} {c.reference}")
        return 0
    return {"run": run, "candidates": candidates, "report": report}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
