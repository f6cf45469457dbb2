r"""Q-landscape modality (paper App. E.2, Fig. 6): how many modes does Q(s, .) have, and do the
heads' candidates sit on different ones?

    python -m experiments.q_landscape --run-dir RUN_DIR --out-dir DIR [--num-states 10] \
        [--num-actions 3000] [--projection auto|umap|pca] [--knn 10] [--q mean|min]

From a trained run's newest checkpoint (an esac-train run directory, or the run/ that
experiments.swimmer_gaits writes) it takes `--num-states` reference states from one deterministic
rollout of the run's own evaluation rule (evenly spaced over the episode: the replay buffer is not
needed, and the paper also draws its states from an on-policy rollout), and evaluates the critics
at each on the same `--num-actions` actions drawn uniformly from [-1, 1]^d. Q is the mean over the
critics (--q mean) or the min over them (--q min), normalised to [0, 1] per state for colour.

Modes, on the k-NN graph of the uniform actions in action space (Euclidean, k = --knn): a k-NN
local maximum is an action whose Q exceeds that of each of its k nearest neighbours (reported as
`knn_maxima`; a tilted plane already has many on the boundary of the sampled box), and a mode is a
peak that survives persistence merging (`persistent_modes`): it stands at least --prominence x the
state's Q range above the saddle joining it to a higher peak. `modes` counts those in action space,
`modes_2d` on the 2-D embedding. The projection is UMAP when `umap-learn` imports, else PCA by
numpy SVD (--projection forces one); it is fitted once on the shared action set, so every state's
panel has the same layout. Each head's eval_candidates candidates are overlaid, and each head's
own-pair-best candidate is assigned the mode of its nearest uniform action (the mode's basin), to
count the distinct modes the heads' choices occupy.

Writes DIR/q_landscape.jsonl (one row per state), DIR/q_landscape.png (embedding coloured by Q,
local maxima and head candidates) and DIR/q_hist.png (Q distributions over the random actions).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence

import numpy as np

from esac_mjx.provenance import device_name

PROJECTIONS = ("auto", "umap", "pca")
Q_RULES = ("mean", "min")


# ----------------------------------------------------------------------------- numpy analysis
def knn_graph(points: np.ndarray, k: int) -> np.ndarray:
    """(n, k) indices of each row's k nearest other rows (Euclidean)."""
    pts = np.asarray(points, np.float64)
    sq = np.sum(pts**2, axis=1)
    d2 = sq[:, None] + sq[None, :] - 2.0 * pts @ pts.T
    np.fill_diagonal(d2, np.inf)
    return np.argpartition(d2, k, axis=1)[:, :k]


def knn_local_maxima(points: np.ndarray, q: np.ndarray, k: int) -> np.ndarray:
    """Indices of the points whose q exceeds the q of all of their k nearest neighbours."""
    return np.flatnonzero(np.all(q[:, None] > q[knn_graph(points, k)], axis=1))


def persistent_modes(points: np.ndarray, q: np.ndarray, k: int, tau: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Modes that stand out by at least `tau` (ToMATo, Chazal et al. 2013, on the symmetrised
    k-NN graph): points join the graph in decreasing q; a point touching two clusters merges the
    one with the lower peak into the other when that peak rises less than `tau` above the point
    (the saddle). Returns (peak indices, highest first; each point's peak). Small bumps, and the
    many k-NN maxima a tilted plane has on the boundary of a sampled box, merge away."""
    nbrs = knn_graph(points, k)
    n = len(q)
    adj: list[set[int]] = [set(map(int, row)) for row in nbrs]
    for i, row in enumerate(nbrs):
        for j in row:
            adj[int(j)].add(i)
    root = np.full(n, -1)

    def find(i: int) -> int:
        while root[i] != i:
            root[i] = root[root[i]]
            i = root[i]
        return i

    for i in np.argsort(-q, kind="stable"):
        roots = {find(j) for j in adj[i] if root[j] >= 0}
        if not roots:
            root[i] = i
            continue
        top = max(roots, key=lambda r: q[r])
        root[i] = top
        for r in roots - {top}:
            if q[r] - q[i] < tau:
                root[r] = top
    labels = np.array([find(i) for i in range(n)])
    peaks = np.unique(labels)
    return peaks[np.argsort(-q[peaks])], labels


def pca_fit(x: np.ndarray, dim: int = 2):
    """A projection x -> its top-`dim` principal components (numpy SVD of the centred x)."""
    mean = x.mean(0)
    _, _, vt = np.linalg.svd(x - mean, full_matrices=False)
    return lambda y: (np.asarray(y, np.float64) - mean) @ vt[:dim].T


def projection(x: np.ndarray, which: str, seed: int = 0):
    """(name, fitted projection fn) for the action set x: UMAP where it imports, else PCA."""
    if which in ("auto", "umap"):
        try:
            import umap
        except ImportError:
            if which == "umap":
                raise
        else:
            model = umap.UMAP(n_components=2, random_state=seed).fit(x)
            return "umap", lambda y: np.asarray(model.transform(np.asarray(y)), np.float64)
    return "pca", pca_fit(x)


# ----------------------------------------------------------------------------- critics (jax)
def reference_states(agent, params: dict, env, num: int, steps: int, key) -> np.ndarray:
    """`num` observations evenly spaced over one deterministic rollout of `steps` steps, up to
    the episode's end if it terminates earlier."""
    import jax

    from esac_mjx.policy import observe, stats_of
    stats = stats_of(params)

    def body(st, kk):
        o = observe(stats, st.obs[None])
        a = agent.deterministic_action(params["policy"], params["critic"], o, kk)[0]
        nxt = env.step(st, a)
        return nxt, (st.obs, nxt.done)

    k0, k1 = jax.random.split(key)
    roll = jax.jit(lambda k0, k1: jax.lax.scan(body, env.reset(k0), jax.random.split(k1, steps)))
    _, (obs, done) = roll(k0, k1)
    done = np.asarray(done) > 0
    length = int(np.argmax(done)) + 1 if done.any() else steps
    idx = np.linspace(0, length - 1, num).round().astype(int)
    return np.asarray(obs)[idx]


def critic_values(agent, critic: dict, states: np.ndarray, actions: np.ndarray,
                  stats=None) -> np.ndarray:
    """Every critic on every (state, action): (C, S, A); raw `states`, normalised with `stats`
    (a normalize_observations run's statistics) as in training."""
    import jax
    import jax.numpy as jnp

    from esac_mjx.policy import observe
    states = observe(stats, jnp.asarray(states))
    s = jnp.broadcast_to(states[:, None], (len(states), len(actions), states.shape[1]))
    a = jnp.broadcast_to(jnp.asarray(actions)[None], (len(states),) + actions.shape)
    every = jax.jit(jax.vmap(agent.critic_net.apply, in_axes=(0, None, None)))
    return np.asarray(every(critic, s, a))


def head_candidates(agent, params: dict, states: np.ndarray, key) -> tuple[np.ndarray, np.ndarray]:
    """Each head's eval_candidates candidates (K, S, N, d) and each head's own-pair-best of them
    (K, S, d)."""
    import jax
    import jax.numpy as jnp

    from esac_mjx import exploration as xp
    from esac_mjx.policy import observe, stats_of

    obs = observe(stats_of(params), jnp.asarray(states))

    @jax.jit
    def run(key):
        cands, _ = agent.actor.candidates(params["policy"], obs, key, agent.cfg.eval_candidates)
        score = xp.own_pair_score(agent.critic_net, params["critic"], agent.pairs, obs, cands)
        best = jnp.take_along_axis(cands, jnp.argmax(score, -1)[..., None, None], axis=2)[:, :, 0]
        return cands, best

    cands, best = run(key)
    return np.asarray(cands), np.asarray(best)


# ----------------------------------------------------------------------------- figures
def plot(z: np.ndarray, qn: np.ndarray, maxima: list[np.ndarray], cz: np.ndarray, bz: np.ndarray,
         rows: list[dict], name: str, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    S, K = qn.shape[0], cz.shape[0]
    cols = min(S, 5)
    nrow = -(-S // cols)
    fig, axes = plt.subplots(nrow, cols, figsize=(3.4 * cols, 3.2 * nrow), squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i >= S:
            ax.axis("off")
            continue
        sc = ax.scatter(z[:, 0], z[:, 1], c=qn[i], s=3, cmap="viridis", vmin=0, vmax=1)
        ax.scatter(z[maxima[i], 0], z[maxima[i], 1], marker="*", s=90, c="red", edgecolor="k",
                   lw=0.4, label="mode peak")
        for k in range(K):
            ax.scatter(cz[k, i, :, 0], cz[k, i, :, 1], s=9, marker="x", color=f"C{k}", alpha=0.8)
            ax.scatter(bz[k, i, 0], bz[k, i, 1], s=60, marker="o", color=f"C{k}", edgecolor="w",
                       label=f"head {k}")
        ax.set_title(f"state {i}: {rows[i]['modes']} modes, heads on {rows[i]['head_modes']}",
                     fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    axes.flat[0].legend(fontsize=6, loc="lower left")
    fig.colorbar(sc, ax=axes, shrink=0.6, label="normalised Q")
    fig.suptitle(f"Q over uniform actions ({name.upper()} of the action set)")
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_hist(q: np.ndarray, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    S = q.shape[0]
    cols = min(S, 5)
    fig, axes = plt.subplots(-(-S // cols), cols, figsize=(3 * cols, 2.3 * -(-S // cols)),
                             squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i < S:
            ax.hist(q[i], bins=50, color="C0")
            ax.set_title(f"state {i}", fontsize=8)
        else:
            ax.axis("off")
    fig.supxlabel("Q over uniform random actions")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ----------------------------------------------------------------------------- CLI
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.q_landscape", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run-dir", required=True, help="a run directory with checkpoints/")
    p.add_argument("--out-dir", required=True)
    p.add_argument("--num-states", type=int, default=10)
    p.add_argument("--num-actions", type=int, default=3000)
    p.add_argument("--rollout-steps", type=int, default=1000, help="length of the rollout the "
                   "reference states are taken from")
    p.add_argument("--projection", default="auto", help=f"one of {PROJECTIONS}")
    p.add_argument("--knn", type=int, default=10, help="k of the k-NN graph")
    p.add_argument("--prominence", type=float, default=0.1, help="a mode's least rise above its "
                   "saddle, as a fraction of the state's Q range")
    p.add_argument("--q", default="mean", help=f"critic aggregate, one of {Q_RULES}")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    from esac_mjx.checkpoint import saved_steps

    for name, value, allowed in (("--projection", a.projection, PROJECTIONS),
                                 ("--q", a.q, Q_RULES)):
        if value not in allowed:
            p.error(f"{name} {value!r} is not allowed; choose one of {list(allowed)}")
    for name, value, low in (("--num-states", a.num_states, 1), ("--knn", a.knn, 1),
                             ("--rollout-steps", a.rollout_steps, 1)):
        if value < low:
            p.error(f"{name} {value} must be >= {low}")
    if not 0.0 <= a.prominence <= 1.0:
        p.error(f"--prominence {a.prominence} must lie in [0, 1]")
    if a.num_actions <= a.knn:
        p.error(f"--num-actions {a.num_actions} must exceed --knn {a.knn}")
    if a.num_states > a.rollout_steps:
        p.error(f"--num-states {a.num_states} exceeds --rollout-steps {a.rollout_steps}")
    if not saved_steps(a.run_dir):
        p.error(f"--run-dir {a.run_dir!r} holds no finished checkpoint "
                "(RUN_DIR/checkpoints/<step>)")
    if a.projection == "umap":
        try:
            import umap  # noqa: F401
        except ImportError:
            p.error("--projection umap needs the umap-learn package (pip install umap-learn)")
    return run(a)


def run(a: argparse.Namespace) -> int:
    import jax

    from esac_mjx import envs
    from esac_mjx.agent import Agent
    from esac_mjx.checkpoint import load_params
    from esac_mjx.policy import stats_of

    cfg, meta, params = load_params(os.path.join(a.run_dir, "checkpoints"))
    if cfg.backbone == "gaussian":
        print(f"{a.run_dir} is a Gaussian-actor run; the head overlay needs a generative backbone",
              file=sys.stderr)
        return 2
    params = jax.tree_util.tree_map(jax.numpy.asarray, params)
    env = envs.make_env(meta["env"])
    obs_dim, act_dim = envs.env_dims(env)
    agent = Agent(cfg, obs_dim, act_dim, total_updates=1)
    key = jax.random.PRNGKey(a.seed)
    k_roll, k_cand = jax.random.split(key)
    states = reference_states(agent, params, env, a.num_states, a.rollout_steps, k_roll)
    actions = np.random.default_rng(a.seed).uniform(-1.0, 1.0, (a.num_actions, act_dim))
    qc = critic_values(agent, params["critic"], states, actions.astype(np.float32),
                       stats_of(params))  # (C, S, A)
    q = qc.mean(0) if a.q == "mean" else qc.min(0)
    lo, hi = q.min(1, keepdims=True), q.max(1, keepdims=True)
    qn = (q - lo) / np.maximum(hi - lo, 1e-12)
    cands, best = head_candidates(agent, params, states, k_cand)
    name, proj = projection(actions, a.projection, a.seed)
    z, cz = proj(actions), proj(cands.reshape(-1, act_dim)).reshape(cands.shape[:-1] + (2,))
    bz = proj(best.reshape(-1, act_dim)).reshape(best.shape[:-1] + (2,))
    os.makedirs(a.out_dir, exist_ok=True)
    rows, maxima = [], []
    base = {"env": meta["env"], "run_dir": a.run_dir, "env_steps": int(meta["num_timesteps"]),
            "num_heads": cfg.num_heads, "num_actions": a.num_actions, "knn": a.knn, "q": a.q,
            "projection": name, "device": device_name(),
            "date": time.strftime("%Y-%m-%d"), "states_from": "deterministic rollout"}
    nearest = lambda x: np.argmin(np.linalg.norm(x[:, None] - actions[None], axis=-1), axis=1)
    for i in range(a.num_states):
        tau = a.prominence * float(q[i].max() - q[i].min())
        peaks, labels = persistent_modes(actions, q[i], a.knn, tau)
        peaks_2d, _ = persistent_modes(z, q[i], a.knn, tau)
        head_modes = [int(labels[j]) for j in nearest(best[:, i])]  # a mode = its peak's index
        rows.append({**base, "state": i, "modes": int(len(peaks)), "modes_2d": int(len(peaks_2d)),
                     "knn_maxima": int(len(knn_local_maxima(actions, q[i], a.knn))),
                     "head_modes": len(set(head_modes)), "head_mode_peak_index": head_modes,
                     "prominence": a.prominence, "q_min": float(q[i].min()),
                     "q_max": float(q[i].max()), "q_std": float(q[i].std()),
                     "critic_spread": float(qc[:, i].std(0).mean())})
        maxima.append(peaks)
    with open(os.path.join(a.out_dir, "q_landscape.jsonl"), "w") as fh:
        fh.writelines(json.dumps(r) + "\n" for r in rows)
    plot(z, qn, maxima, cz, bz, rows, name, os.path.join(a.out_dir, "q_landscape.png"))
    plot_hist(q, os.path.join(a.out_dir, "q_hist.png"))
    for r in rows:
        print(f"state {r['state']}: {r['modes']} modes in action space ({r['modes_2d']} in 2-D, "
              f"{r['knn_maxima']} k-NN maxima), heads' best candidates on {r['head_modes']} of "
              f"them; Q {r['q_min']:.3g}..{r['q_max']:.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
