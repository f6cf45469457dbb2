"""Shared-critic collapse (paper Thm. 1, Fig. 2 and 4): ESAC with critic_mode="shared" vs
"independent", same seeds and budget, all seeds in one program per mode. Two more modes are
Theorem 1's variants under the shared critic: "shared_backbone" (policy_sharing="backbone": one
torso tied across the heads, the theorem's own setting) and "shared_prior" (randomized prior
functions, prior_scale = --prior-scale), which the paper argues cannot stop the collapse either.
Their param_distance counts every policy leaf: the tied torso (0 across heads) and, for
shared_prior, the fixed priors (different across heads by construction) too.

python -m experiments.collapse --env ant --num-timesteps 300000 --num-seeds 3 --out-dir collapse/
Writes diag.jsonl (per epoch, per seed), curves.png (cosine, function and parameter distance)
and pca.png (K x N candidate actions at the end, per-head centroids) for each mode.
`--modes shared` and `--modes independent` may run as two processes at once into one out-dir
(on one GPU at 5 envs each is latency-bound, so the two overlap); `--plot-only` then draws the
figures from what both wrote (diag.jsonl, cands_<mode>.npy). With --checkpoint-dir a mode cut
short (e.g. by a job's time limit) continues from its last finished epoch when run again.
`--independent-from SWEEP_JSONL GROUP_DIR` takes the independent arm from a checkpointed sweep
group of the same configuration (the exploration ablation's TIDE run) instead of training it."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import esac_mjx
from esac_mjx import envs, presets
from esac_mjx.checkpoint import saved_steps
from esac_mjx.policy import observe, stats_of
from esac_mjx.provenance import device_name
from experiments.cli_args import add_flags
from experiments.sweep import parse_override, read_rows, resume_point

MODES = ("shared", "independent")                 # the default pair: the critic modes
VARIANTS = ("shared_backbone", "shared_prior")     # Theorem 1's variants, on request
ALL_MODES = MODES + VARIANTS
COLORS = {"shared": "tab:red", "independent": "tab:blue", "shared_backbone": "tab:purple",
          "shared_prior": "tab:orange"}


def arm_config(mode: str, prior_scale: float = 1.0) -> dict:
    """The config fields that make `mode` (before --override)."""
    arms = {"shared": {"critic_mode": "shared"}, "independent": {"critic_mode": "independent"},
            "shared_backbone": {"critic_mode": "shared", "policy_sharing": "backbone"},
            "shared_prior": {"critic_mode": "shared", "prior_scale": prior_scale}}
    return arms[mode]


CURVES = ("diag_head_cosine", "diag_head_cosine_state_mean", "diag_function_distance",
          "diag_param_distance")


def final_candidates(agent, params: dict, obs: np.ndarray, key: jax.Array, n: int) -> np.ndarray:
    """K x N candidate actions of each head in one probe state: (K, N, d)."""
    obs = observe(stats_of(params), jnp.asarray(obs))  # as the networks took it in training
    cands, _ = agent.actor.candidates(params["policy"], obs[None], key, n)
    return np.asarray(cands[:, 0])


def pca_plot(cands: dict[str, np.ndarray], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(cands), figsize=(5 * len(cands), 4.5))
    for ax, (mode, c) in zip(np.atleast_1d(axes), cands.items()):
        K, N, d = c.shape
        flat = c.reshape(K * N, d) - c.reshape(K * N, d).mean(0)
        _, _, vt = np.linalg.svd(flat, full_matrices=False)
        z = flat @ vt[:2].T
        for k in range(K):
            zk = z[k * N:(k + 1) * N]
            color = f"C{k}"  # centroid in its head's colour
            ax.scatter(zk[:, 0], zk[:, 1], s=8, alpha=0.5, color=color, label=f"head {k}")
            ax.scatter(*zk.mean(0), marker="X", s=120, color=color, edgecolor="k")
        ax.set_title(f"{mode}: K x N candidates (PCA)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def curves_plot(rows: list[dict], path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(CURVES), figsize=(5 * len(CURVES), 3.8))
    for ax, key in zip(axes, CURVES):
        for mode, color in COLORS.items():
            rs = [r for r in rows if r["mode"] == mode and key in r]
            steps = sorted({r["env_steps"] for r in rs})
            vals = np.array([[r[key] for r in rs if r["env_steps"] == s] for s in steps])
            if not len(vals):
                continue
            m, sd = vals.mean(1), vals.std(1)
            ax.plot(steps, m, color=color, label=f"{mode} Q")
            ax.fill_between(steps, m - sd, m + sd, color=color, alpha=0.2)
        ax.set_title(key.replace("diag_", ""))
        ax.set_xlabel("env steps")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    add_flags(p, env="ant", preset="esac_flow", num_timesteps=300_000, num_seeds=3, num_envs=5,
              num_evals=10, episode_length=1000, override=[], checkpoint_dir=None)
    p.add_argument("--out-dir", default="collapse")
    p.add_argument("--modes", default=",".join(MODES),
                   help=f"comma list of modes to run, from {ALL_MODES}")
    p.add_argument("--prior-scale", type=float, default=1.0,
                   help="prior_scale of the shared_prior mode")
    p.add_argument("--plot-only", action="store_true", help="only draw the figures from --out-dir")
    p.add_argument("--independent-from", nargs=2, metavar=("SWEEP_JSONL", "GROUP_DIR"),
                   default=None,
                   help="take the independent arm from an experiments.sweep group (its rows and "
                   "final checkpoint) instead of training it here; with --plot-only, only that")
    a = p.parse_args(argv)
    modes = a.modes.split(",")
    if any(m not in ALL_MODES for m in modes):
        raise SystemExit(f"--modes {a.modes!r}: each must be one of {ALL_MODES}")
    try:
        over = parse_override(" ".join(a.override))
    except ValueError as e:
        p.error(str(e))
    for mode in modes:  # every arm's config is checked before anything trains
        try:
            presets.get(a.preset, **{**arm_config(mode, a.prior_scale), **over})
        except (TypeError, ValueError) as e:
            p.error(f"mode {mode}: {e}")
    os.makedirs(a.out_dir, exist_ok=True)
    if a.independent_from:
        print(f"imported {import_sweep_run(a.out_dir, *a.independent_from)} rows of the "
              "independent arm")
    if a.plot_only:
        return plot_dir(a.out_dir)
    device = device_name()
    for mode in modes:
        cfg = presets.get(a.preset, **{**arm_config(mode, a.prior_scale), **over})

        def progress(step, m, mode=mode):
            for i in range(a.num_seeds):
                r = {"mode": mode, "seed": i, "env_steps": step, "device": device,
                     "date": time.strftime("%Y-%m-%d"),
                     "eval_return": float(m["eval_return_mean"][i])}
                r.update({k: float(np.asarray(v)[i]) for k, v in m.items()
                          if k.startswith("diag_")})
                with open(os.path.join(a.out_dir, "diag.jsonl"), "a") as fh:
                    fh.write(json.dumps(r) + "\n")
            print(mode, step, {k: round(float(np.mean(v)), 3) for k, v in m.items()
                               if k in CURVES + ("eval_return_mean",)}, flush=True)

        ckpt = {}
        if a.checkpoint_dir:
            mdir = os.path.join(a.checkpoint_dir, mode)
            if os.path.exists(cands_file(a.out_dir, mode)) and saved_steps(mdir):
                print(f"{mode}: finished in {a.out_dir}, skipped")
                continue
            restore, _ = resume_point(mdir)
            ckpt = {"checkpoint_logdir": os.path.join(mdir, "checkpoints"),
                    "restore_checkpoint_path": restore}
            print(f"{mode}: " + (f"resuming {restore}" if restore else f"checkpoints in {mdir}"),
                  flush=True)
        # by name: a repeated call (a resume) reuses the trainer of the last one
        mp, params, _ = esac_mjx.train(a.env, a.num_timesteps, config=cfg, num_envs=a.num_envs,
                                       episode_length=a.episode_length, num_seeds=a.num_seeds,
                                       num_evals=a.num_evals, progress_fn=progress,
                                       native_metrics=True, **ckpt)
        seed0 = jax.tree_util.tree_map(lambda x: x[0], params)
        save_candidates(a.out_dir, mode, envs.make_env(a.env), cfg, seed0)
        plot_dir(a.out_dir)  # after each mode, so a run cut short still leaves its figures
    return 0


def cands_file(out_dir: str, mode: str) -> str:
    """Where save_candidates puts a mode's candidates."""
    return os.path.join(out_dir, f"cands_{mode}.npy")


def save_candidates(out_dir: str, mode: str, env, cfg, params: dict) -> str:
    """out_dir/cands_<mode>.npy (returned; out_dir made if missing): seed 0's K x N candidates
    in one fixed probe state (same state and key for every mode, so the PCA panels compare like
    with like)."""
    from esac_mjx.agent import Agent
    obs_dim, act_dim = envs.env_dims(env)
    agent = Agent(cfg, obs_dim, act_dim, 1)
    obs = np.asarray(jax.jit(env.reset)(jax.random.PRNGKey(123)).obs)
    os.makedirs(out_dir, exist_ok=True)
    path = cands_file(out_dir, mode)
    np.save(path, final_candidates(agent, params, obs, jax.random.PRNGKey(7), cfg.num_particles))
    return path


def import_sweep_run(out_dir: str, sweep_jsonl: str, group: str) -> int:
    """The independent-critic arm from an experiments.sweep group instead of a run of its own:
    the exploration ablation's TIDE group is the same configuration (critic_mode="independent" is
    the preset default), so one GPU run serves both experiments. Its epoch rows (chosen by the
    group's run_id, and carrying diag_*) become this experiment's "independent" rows and its
    final checkpoint gives cands_independent.npy. `group` is the sweep's group directory
    (experiments.sweep.group_dir). Returns the number of rows imported."""
    from esac_mjx.checkpoint import load_params
    with open(os.path.join(group, "run_id")) as fh:
        run_id = fh.read().strip()
    rows = [r for r in read_rows(sweep_jsonl)
            if r.get("run_id") == run_id and not r.get("final") and "error" not in r]
    if not rows or not saved_steps(group):
        raise SystemExit(f"{sweep_jsonl} has no epoch rows of run {run_id} ({group}), or {group} "
                         "no checkpoint")
    cfg, _, params = load_params(os.path.join(group, "checkpoints"))
    if cfg.critic_mode != "independent":
        raise SystemExit(f"{group} ran critic_mode={cfg.critic_mode!r}, not 'independent'")
    path = os.path.join(out_dir, "diag.jsonl")
    kept = []
    if os.path.exists(path):
        with open(path) as fh:
            kept = [x for x in fh if x.strip() and json.loads(x)["mode"] != "independent"]
    with open(path, "w") as fh:
        fh.writelines(kept)
        for r in rows:
            d = {"mode": "independent", "seed": r["seed"], "env_steps": r["env_steps"],
                 "device": r["device"], "date": r["date"][:10],
                 "eval_return": r["eval_return_mean"], "from_sweep": r["label"]}
            fh.write(json.dumps({**d, **{k: v for k, v in r.items() if k.startswith("diag_")}})
                     + "\n")
    save_candidates(out_dir, "independent", envs.make_env(rows[0]["env"]), cfg, params)
    return len(rows)


SUMMARY = ("eval_return",) + CURVES + ("diag_action_std", "diag_critic_distance_ratio",
                                       "diag_delta_ratio")


def summary_table(rows: list[dict]) -> str:
    """Markdown: per mode, each quantity's mean ± std over seeds at the first env step where it
    was measured and at the last one (so a table shows the direction of travel)."""
    lines = ["| mode | env steps | " + " | ".join(k.replace("diag_", "") for k in SUMMARY) + " |",
             "|---" * (len(SUMMARY) + 2) + "|"]
    for mode in ALL_MODES:
        rs = [r for r in rows if r["mode"] == mode and "diag_head_cosine" in r]
        steps = sorted({r["env_steps"] for r in rs})
        for step in dict.fromkeys([steps[0], steps[-1]] if steps else []):
            cells = []
            for k in SUMMARY:
                v = np.array([r[k] for r in rs if r["env_steps"] == step and k in r], np.float64)
                cells.append(f"{v.mean():.3g} ± {v.std():.2g}" if len(v) else "–")
            n = len({r["seed"] for r in rs if r["env_steps"] == step})
            lines.append(f"| {mode} (n={n}) | {step} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_dir(out_dir: str) -> int:
    """curves.png, pca.png and summary.md from whatever modes out_dir holds."""
    path = os.path.join(out_dir, "diag.jsonl")
    if not os.path.exists(path):
        raise SystemExit(f"{path} does not exist: run the experiment into {out_dir} first")
    with open(path) as fh:
        rows = [json.loads(x) for x in fh if x.strip()]
    curves_plot(rows, os.path.join(out_dir, "curves.png"))
    table = summary_table(rows)
    with open(os.path.join(out_dir, "summary.md"), "w") as fh:
        fh.write(table)
    print(table, end="")
    cands = {m: np.load(cands_file(out_dir, m)) for m in ALL_MODES
             if os.path.exists(cands_file(out_dir, m))}
    if cands:
        pca_plot(cands, os.path.join(out_dir, "pca.png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
