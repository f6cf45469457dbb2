r"""Swimmer gait spectrum (paper App. E.1, Fig. 5): do the K heads settle on different gaits?

    python -m experiments.swimmer_gaits --out-dir DIR [--env playground:SwimmerSwimmer6] \
        [--preset esac_flow] [--num-timesteps 1000000] [--override KEY=VALUE ...] \
        [--run-dir RUN_DIR] [--pick own|mean] [--rollout-steps 1000]

Trains the preset on the env (or, with --run-dir, loads an esac-train run directory's newest
checkpoint, or a previous call's DIR/run), then for each head k rolls out one deterministic
episode acting with head k alone: head k's eval_candidates chains from fixed latents, the
candidate picked by head k's own critic pair (--pick own: min of Q_k, Q_{k+1 mod K}, the rule
each head is trained with) or by the mean over all critics (--pick mean, the evaluation rule
restricted to head k's candidates); no exploration noise. From the joint-angle time series
(hinge joints other than the root) it computes each joint's dominant frequency (FFT of the
Hann-windowed, mean-removed series, DC bin excluded), the head's gait frequency (the peak of the
power summed over joints) and the phase lag between consecutive joints (the cross-spectrum's
phase at the gait frequency; > 0: joint j leads joint j + 1), plus the action spectrum's peak
(the quantity the paper's Fig. 5 plots).

Writes DIR/gaits.jsonl (one row per head), DIR/gaits.png (per head: joint angles, spectra, phase
lags; and gait frequency against return) and DIR/run (the trained run's checkpoints).

Playground's dm_control-suite envs need `mujoco_playground` (the `playground` extra); they import
and run without warp-lang: `pip install --no-deps playground==0.2.0 tqdm lxml`.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from esac_mjx.provenance import device_name

PICKS = ("own", "mean")


# ----------------------------------------------------------------------------- spectra (numpy)
def spectrum(x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(freqs in Hz, complex rFFT along axis 0) of the mean-removed, Hann-windowed x (T, ...)."""
    x = np.asarray(x, np.float64)
    w = np.hanning(x.shape[0]).reshape((-1,) + (1,) * (x.ndim - 1))
    return np.fft.rfftfreq(x.shape[0], dt), np.fft.rfft((x - x.mean(0)) * w, axis=0)


def dominant_bin(power: np.ndarray) -> np.ndarray:
    """Index of the largest power along axis 0, the DC bin (0) excluded."""
    return 1 + np.argmax(power[1:], axis=0)


def gait_analysis(angles: np.ndarray, dt: float) -> dict[str, Any]:
    """angles (T, J) -> joint frequencies, gait frequency and consecutive-joint phase lags."""
    freqs, X = spectrum(angles, dt)
    power = np.abs(X) ** 2
    joint_bins = dominant_bin(power)
    g = int(dominant_bin(power.sum(axis=1)))
    lags = np.angle(X[g, :-1] * np.conj(X[g, 1:]))  # in (-pi, pi]
    return {"joint_freqs_hz": freqs[joint_bins].tolist(), "gait_freq_hz": float(freqs[g]),
            "phase_lags_rad": lags.tolist(), "freq_resolution_hz": float(freqs[1])}


def action_frequency(actions: np.ndarray, dt: float) -> float:
    """Peak of the action power spectrum summed over action dims (DC excluded), in Hz."""
    freqs, X = spectrum(actions, dt)
    return float(freqs[dominant_bin((np.abs(X) ** 2).sum(axis=1))])


# ----------------------------------------------------------------------------- rollouts (jax)
def joint_qpos_index(mj_model) -> list[int]:
    """qpos addresses of the hinge joints that are not the free-floating root's."""
    import mujoco
    out = []
    for j in range(mj_model.njnt):
        name = mj_model.joint(j).name
        hinge = int(mj_model.jnt_type[j]) == int(mujoco.mjtJoint.mjJNT_HINGE)
        if hinge and not name.startswith("root"):
            out.append(int(mj_model.jnt_qposadr[j]))
    return out


def head_rollouts(agent, params: dict, env, steps: int, pick: str, key) -> dict[str, np.ndarray]:
    """One deterministic episode per head, acting with that head's candidates only.
    Returns qpos (K, T, nq), actions (K, T, d), returns (K,)."""
    import jax
    import jax.numpy as jnp

    from esac_mjx import exploration as xp
    from esac_mjx.losses import take_heads
    from esac_mjx.policy import observe, stats_of

    K, n = agent.cfg.num_heads, agent.cfg.eval_candidates
    params = jax.tree_util.tree_map(jnp.asarray, params)  # checkpoints load as numpy
    stats = stats_of(params)

    def act(k, obs, kk):
        obs = observe(stats, obs)  # as the networks took it in training
        head = take_heads(params["policy"], k[None])
        cands, _ = agent.actor.candidates(head, obs, kk, n)  # (1, 1, n, d)
        if pick == "own":
            score = xp.own_pair_score(agent.critic_net, params["critic"], agent.pairs[k][None],
                                      obs, cands)
        else:
            score = xp.all_q(agent.critic_net, params["critic"], obs, cands).mean(0)
        return xp.pick(cands, score)

    def episode(k):
        k_reset, k_run = jax.random.split(key)  # every head: same start and same latents
        st = env.reset(k_reset)

        def body(c, kk):
            st, ret, alive = c
            a = act(k, st.obs[None], kk)[0]
            st = env.step(st, a)
            ret = ret + alive * st.reward
            return (st, ret, alive * (1.0 - st.done)), (st.pipeline_state.q, a)

        (_, ret, _), (q, a) = jax.lax.scan(body, (st, 0.0, 1.0), jax.random.split(k_run, steps))
        return q, a, ret

    q, a, ret = jax.jit(jax.vmap(episode))(jnp.arange(K))
    return {"qpos": np.asarray(q), "actions": np.asarray(a), "returns": np.asarray(ret)}


# ----------------------------------------------------------------------------- figure
def plot(rows: list[dict], angles: np.ndarray, dt: float, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    K, T, J = angles.shape
    fig, axes = plt.subplots(K + 1, 3, figsize=(14, 2.3 * (K + 1)), squeeze=False)
    t = np.arange(T) * dt
    show = t <= min(t[-1], 10.0)
    for k, r in enumerate(rows):
        ax_t, ax_f, ax_p = axes[k]
        for j in range(J):
            ax_t.plot(t[show], angles[k, show, j], lw=0.8, label=f"joint {j}")
        ax_t.set_ylabel(f"head {k}\nangle (rad)")
        freqs, X = spectrum(angles[k], dt)
        for j in range(J):
            ax_f.semilogy(freqs[1:], np.abs(X[1:, j]) ** 2 + 1e-12, lw=0.8)
        ax_f.axvline(r["gait_freq_hz"], color="k", ls="--", lw=0.8)
        ax_f.set_xlim(0, min(freqs[-1], 5.0))
        ax_f.set_title(f"gait {r['gait_freq_hz']:.2f} Hz, return {r['return']:.1f}", fontsize=9)
        ax_p.bar(np.arange(J - 1), r["phase_lags_rad"], color=f"C{k}")
        ax_p.set_ylim(-np.pi, np.pi)
        ax_p.set_xticks(np.arange(J - 1), [f"{j}-{j + 1}" for j in range(J - 1)])
        ax_p.set_ylabel("phase lag (rad)")
    axes[0, 0].legend(fontsize=6, ncol=2)
    axes[K - 1, 0].set_xlabel("time (s)")
    axes[K - 1, 1].set_xlabel("frequency (Hz)")
    ax = axes[K, 0]
    for k, r in enumerate(rows):
        ax.scatter(r["gait_freq_hz"], r["return"], color=f"C{k}", s=60, label=f"head {k}")
    ax.set_xlabel("gait frequency (Hz)")
    ax.set_ylabel("episode return")
    ax.legend(fontsize=7)
    ax = axes[K, 1]
    for k, r in enumerate(rows):
        ax.scatter(r["action_freq_hz"], r["return"], color=f"C{k}", s=60, marker="s")
    ax.set_xlabel("action-spectrum peak (Hz)")
    axes[K, 2].axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ----------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.swimmer_gaits", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out-dir", required=True)
    p.add_argument("--env", default="playground:SwimmerSwimmer6",
                   help="env to train on (with --run-dir: the run's own env is used)")
    p.add_argument("--preset", default="esac_flow")
    p.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                   help="config fields (repeatable, parsed as by experiments.sweep)")
    p.add_argument("--num-timesteps", type=int, default=1_000_000)
    p.add_argument("--num-envs", type=int, default=5)
    p.add_argument("--episode-length", type=int, default=1000)
    p.add_argument("--num-evals", type=int, default=10)
    p.add_argument("--num-eval-envs", type=int, default=10)
    p.add_argument("--seed", type=int, default=100, help="the paper's Fig. 5 uses seed 100")
    p.add_argument("--run-dir", default=None, help="analyse this run's newest checkpoint instead "
                   "of training (an esac-train run directory or a previous --out-dir's run/)")
    p.add_argument("--pick", default="own", help=f"candidate rule per head, one of {PICKS}")
    p.add_argument("--rollout-steps", type=int, default=1000)
    a = p.parse_args(argv)
    from experiments.sweep import parse_override

    if a.pick not in PICKS:
        p.error(f"--pick {a.pick!r} is not allowed; choose one of {list(PICKS)}")
    if a.rollout_steps < 16:
        p.error(f"--rollout-steps {a.rollout_steps} is too short for a spectrum; use >= 16")
    from esac_mjx.checkpoint import saved_steps

    if a.run_dir is not None and not saved_steps(a.run_dir):
        p.error(f"--run-dir {a.run_dir!r} holds no finished checkpoint "
                "(RUN_DIR/checkpoints/<step>)")
    own = os.path.join(a.out_dir, "run")
    if a.run_dir is None and saved_steps(own):
        p.error(f"{own} already holds a trained run: pass --run-dir {own} to analyse it again, "
                "or choose another --out-dir")
    try:
        from esac_mjx import envs, presets
        cfg = presets.get(a.preset, **parse_override(" ".join(a.override)))
        if a.run_dir is None:
            envs.check_name(a.env)
    except (ValueError, TypeError, ImportError) as e:
        p.error(str(e))
    if cfg.backbone == "gaussian":
        p.error(f"preset {a.preset!r} has a Gaussian actor; the per-head rollouts need a "
                "generative backbone")
    return run(a, cfg)


def run(a: argparse.Namespace, cfg) -> int:
    import jax

    import esac_mjx
    from esac_mjx import envs
    from esac_mjx.agent import Agent
    from esac_mjx.checkpoint import load_params

    os.makedirs(a.out_dir, exist_ok=True)
    source, run_dir = "checkpoint", a.run_dir
    if run_dir is None:
        run_dir, source = os.path.join(a.out_dir, "run"), "trained"
        esac_mjx.train(a.env, a.num_timesteps, config=cfg, num_envs=a.num_envs,
                       episode_length=a.episode_length, num_seeds=1, seed=a.seed,
                       num_evals=a.num_evals, num_eval_envs=a.num_eval_envs,
                       checkpoint_logdir=os.path.join(run_dir, "checkpoints"),
                       progress_fn=lambda s, m: print(f"step {s}: eval "
                                                      f"{float(m['eval_return_mean'][0]):.2f}",
                                                      flush=True))
    cfg, meta, params = load_params(os.path.join(run_dir, "checkpoints"))
    if cfg.backbone == "gaussian":
        print(f"{run_dir} is a Gaussian-actor run; the per-head rollouts need a generative "
              "backbone", file=sys.stderr)
        return 2
    env = envs.make_env(meta["env"])
    obs_dim, act_dim = envs.env_dims(env)
    agent = Agent(cfg, obs_dim, act_dim, total_updates=1)
    roll = head_rollouts(agent, params, env, a.rollout_steps, a.pick, jax.random.PRNGKey(a.seed))
    idx = joint_qpos_index(env.sys.mj_model)
    angles = roll["qpos"][:, :, idx]
    dt = float(env.dt)
    base = {"env": meta["env"], "backbone": cfg.backbone, "pick": a.pick, "source": source,
            "run_dir": run_dir,
            "env_steps": int(meta.get("num_timesteps", 0)), "rollout_steps": a.rollout_steps,
            "dt": dt, "device": device_name(),
            "date": time.strftime("%Y-%m-%d"), "num_heads": cfg.num_heads}
    rows = []
    for k in range(cfg.num_heads):
        rows.append({**base, "head": k, "return": float(roll["returns"][k]),
                     **gait_analysis(angles[k], dt),
                     "action_freq_hz": action_frequency(roll["actions"][k], dt)})
    with open(os.path.join(a.out_dir, "gaits.jsonl"), "w") as fh:
        fh.writelines(json.dumps(r) + "\n" for r in rows)
    np.savez(os.path.join(a.out_dir, "rollouts.npz"), angles=angles, actions=roll["actions"],
             returns=roll["returns"])
    plot(rows, angles, dt, os.path.join(a.out_dir, "gaits.png"))
    for r in rows:
        print(f"head {r['head']}: return {r['return']:.2f}, gait {r['gait_freq_hz']:.3f} Hz, "
              f"action peak {r['action_freq_hz']:.3f} Hz, lags "
              + " ".join(f"{x:+.2f}" for x in r["phase_lags_rad"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
