"""Acting rules over pooled candidates: best-of-N, Thompson, UCB, TIDE (trajectory-integrated
disagreement with its running-correlation gate) and one policy draw, as a table (`RULES`) from
the config's `exploration` name to a scoring function; plus the exploration noise, the state the
rules carry between steps (`ExploreState`) and the deterministic evaluation rule."""
from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from esac_mjx.backbones import Trajectory
from esac_mjx.config import ESACConfig
from esac_mjx.critics import all_q, own_pair_score
from esac_mjx.networks import CriticNet, PolicyNet, policy_forward
from esac_mjx.types import Params

NUM_STATS = 6  # n, sum x, sum y, sum xx, sum yy, sum xy


def trajectory_disagreement(preds: jax.Array) -> jax.Array:
    """preds (K, P, ..., d) -> (...): sqrt(mean_P (mean_d std_K(ddof=1))^2) (paper Eq. 10-11)."""
    delta = jnp.mean(jnp.std(preds, axis=0, ddof=1), axis=-1)  # (P, ...)
    return jnp.sqrt(jnp.mean(delta**2, axis=0))


def point_disagreement(preds: jax.Array) -> jax.Array:
    """Delta_tau for every point: (K, P, ..., d) -> (P, ...)."""
    return jnp.mean(jnp.std(preds, axis=0, ddof=1), axis=-1)


def decision_stats(x: jax.Array, y: jax.Array) -> jax.Array:
    """Sufficient statistics of one decision's candidates; x, y (E, ...) -> (E, 6)."""
    x = x.reshape(x.shape[0], -1)
    y = y.reshape(y.shape[0], -1)
    n = jnp.full((x.shape[0],), x.shape[1], x.dtype)
    return jnp.stack([n, x.sum(1), y.sum(1), (x * x).sum(1), (y * y).sum(1), (x * y).sum(1)],
                     axis=1)


def pearson_from_totals(t: jax.Array) -> jax.Array:
    """Pearson correlation from summed (n, sx, sy, sxx, syy, sxy); 0 when undefined (e.g. empty)."""
    n, sx, sy, sxx, syy, sxy = (t[..., i] for i in range(NUM_STATS))
    safe_n = jnp.maximum(n, 1.0)
    cov = sxy / safe_n - sx * sy / safe_n**2
    vx = sxx / safe_n - (sx / safe_n) ** 2
    vy = syy / safe_n - (sy / safe_n) ** 2
    den = jnp.sqrt(jnp.maximum(vx, 0.0) * jnp.maximum(vy, 0.0))
    return jnp.where((n > 1) & (den > 1e-12), cov / jnp.maximum(den, 1e-12), 0.0)


@flax.struct.dataclass
class TideRing:
    """The last W decisions' statistics; slots never written hold zeros, so totals stay exact."""
    stats: jax.Array  # (W, 6)
    ptr: jax.Array    # int32: next slot

    @staticmethod
    def create(window: int) -> TideRing:
        return TideRing(jnp.zeros((window, NUM_STATS), jnp.float32), jnp.zeros((), jnp.int32))

    def rho(self) -> jax.Array:
        return pearson_from_totals(self.stats.sum(axis=0))

    def push(self, rows: jax.Array) -> TideRing:
        W = self.stats.shape[0]
        if rows.shape[0] > W:  # more decisions in one step than the window holds: keep the newest W
            rows = rows[-W:]
        idx = (self.ptr + jnp.arange(rows.shape[0])) % W
        return TideRing(self.stats.at[idx].set(rows), (self.ptr + rows.shape[0]) % W)


def pick(cands: jax.Array, score: jax.Array) -> jax.Array:
    """cands (K, E, N, d), score (K, E, N) -> per env the argmax over the pooled K x N: (E, d)."""
    K, E, N, d = cands.shape
    flat = jnp.moveaxis(cands, 1, 0).reshape(E, K * N, d)
    best = jnp.argmax(jnp.moveaxis(score, 1, 0).reshape(E, K * N), axis=-1)
    return jnp.take_along_axis(flat, best[:, None, None], axis=1)[:, 0]


def ucb_score(q: jax.Array, beta: float) -> jax.Array:
    return q.mean(0) + beta * q.std(0)


def cross_head_predictions(policy_net: PolicyNet, policy_params: Params, traj: Trajectory,
                           s: jax.Array) -> jax.Array:
    """All K heads' predictions on every candidate's saved chain inputs:
    (K_eval, K_cand, P, E, N, d).
    The diagonal (a head on its own chain) is re-used from the chain; only the K(K-1) off-diagonal
    blocks are computed, in one batched call."""
    K = traj.x.shape[0]
    offs = jnp.arange(1, K)
    cand_of = (jnp.arange(K)[:, None] + offs[None]) % K                 # (K, K-1)
    x_off = traj.x[cand_of]                                             # (K, K-1, P, E, N, d)
    # One time per point and one state per env, broadcast by policy_forward (a hoisted first
    # layer computes their parts at these shapes, the plain MLP on every row).
    t, sb = traj.time[0][:, None, None], s[:, None]                    # (P, 1, 1), (E, 1, obs)
    fwd = lambda p, x, t, s: policy_forward(policy_net, p, x, t, s)
    off = jax.vmap(fwd, in_axes=(0, 0, None, None))(policy_params, x_off, t, sb)
    # ext[h, j]: head h on candidate (h + j) % K
    ext = jnp.concatenate([traj.pred[:, None], off], axis=1)
    idx = (jnp.arange(K)[None, :] - jnp.arange(K)[:, None]) % K  # full[h, c] = ext[h, (c-h)%K]
    return ext[jnp.arange(K)[:, None], idx]


def tide_score(q: jax.Array, preds: jax.Array, ring: TideRing, beta0: float
               ) -> tuple[jax.Array, TideRing, dict[str, jax.Array]]:
    """Score = Qbar + beta_t Delta_traj with beta_t = beta0 max(0, rho_t); rho_t from the ring
    before this step's decisions are pushed. Returns (score, new ring, info)."""
    delta = trajectory_disagreement(jnp.moveaxis(preds, 2, 1))          # (K_cand, E, N)
    sigma_q = q.std(0)
    rho = ring.rho()
    beta = beta0 * jnp.maximum(0.0, rho)
    score = q.mean(0) + beta * delta
    # Stats per decision (env) over its K x N candidates.
    ring = ring.push(decision_stats(jnp.moveaxis(delta, 1, 0), jnp.moveaxis(sigma_q, 1, 0)))
    delta0 = point_disagreement(jnp.moveaxis(preds, 2, 1))[0]            # n = 0 point alone
    info = {"tide_rho": rho, "tide_beta": beta, "delta_traj": delta.mean(),
            "delta_ratio": delta.mean() / jnp.maximum(delta0.mean(), 1e-12)}
    return score, ring, info


# ---------------------------------------------------------------- the acting rules' table
@flax.struct.dataclass
class ExploreState:
    """What the acting rules carry from one env step to the next, per seed."""
    ring: TideRing
    head: jax.Array  # (E,) Thompson head of each env, redrawn at episode start

    @staticmethod
    def create(cfg: ESACConfig, key: jax.Array, num_envs: int) -> ExploreState:
        """An empty TIDE ring (rho = 0: no bonus until decisions accumulate) and a uniform head
        per env."""
        return ExploreState(TideRing.create(cfg.tide_window),
                            jax.random.randint(key, (num_envs,), 0, cfg.num_heads))

    def redraw_heads(self, done: jax.Array, key: jax.Array, num_heads: int) -> ExploreState:
        """A fresh uniform Thompson head for each env whose episode ended (done > 0)."""
        heads = jax.random.randint(key, done.shape, 0, num_heads)
        return self.replace(head=jnp.where(done > 0, heads, self.head))


def exploration_noise(a: jax.Array, log_alpha: jax.Array, noise_scale: float,
                      key: jax.Array) -> jax.Array:
    """clip(a + noise_scale * alpha * z, -1, 1), z ~ N(0, I): the generative actors' Gaussian
    exploration noise, whose entropy the temperature tracks (losses.noise_entropy)."""
    std = noise_scale * jnp.exp(log_alpha)
    return jnp.clip(a + std * jax.random.normal(key, a.shape), -1.0, 1.0)


class Scorer(NamedTuple):
    """The static side of scoring: config and networks."""
    cfg: ESACConfig
    policy_net: PolicyNet
    critic_net: CriticNet
    pairs: jax.Array  # (K, 2) head k's critic pair (critics.critic_pairs)


class Candidates(NamedTuple):
    """What a rule scores: every head's candidates at every env's observation."""
    obs: jax.Array      # (E, obs)
    actions: jax.Array  # (K, E, N, d)
    traj: Trajectory    # the chains' inputs and predictions at the TIDE points
    policy: Params      # the K heads that drew them
    critic: Params      # the C critics


# (scorer, candidates, state, key) -> (score (K, E, N), new state, info); `pick` then takes each
# env's argmax over its pooled K x N candidates. `key` is the rule's own: it shares no stream
# with the chains that drew the candidates or with the exploration noise.
ScoreFn = Callable[[Scorer, Candidates, ExploreState, jax.Array],
                   tuple[jax.Array, ExploreState, dict[str, jax.Array]]]


class ActingRule(NamedTuple):
    score: ScoreFn
    num_candidates: Callable[[ESACConfig], int]  # N per head and env
    doc: str


def _own_head_only(score: jax.Array, head: jax.Array) -> jax.Array:
    """score (K, E, N) kept where k is env e's head, -inf elsewhere: the pooled argmax is then
    the best of that head's own candidates."""
    mine = jnp.arange(score.shape[0])[:, None, None] == head[None, :, None]
    return jnp.where(mine, score, -jnp.inf)


def _best_of_n(sc: Scorer, c: Candidates, ex: ExploreState, key: jax.Array):
    return own_pair_score(sc.critic_net, c.critic, sc.pairs, c.obs, c.actions), ex, {}


def _ucb(sc: Scorer, c: Candidates, ex: ExploreState, key: jax.Array):
    q = all_q(sc.critic_net, c.critic, c.obs, c.actions)                   # (C, K, E, N)
    return ucb_score(q, sc.cfg.ucb_beta), ex, {}


def _tide(sc: Scorer, c: Candidates, ex: ExploreState, key: jax.Array):
    q = all_q(sc.critic_net, c.critic, c.obs, c.actions)
    preds = cross_head_predictions(sc.policy_net, c.policy, c.traj, c.obs)
    score, ring, info = tide_score(q, preds, ex.ring, sc.cfg.tide_beta0)
    return score, ex.replace(ring=ring), info


def _thompson(sc: Scorer, c: Candidates, ex: ExploreState, key: jax.Array):
    # Every head's chains ran on every env, and each env keeps its own head's: K x the acting
    # FLOPs in large batched matmuls, where gathering one parameter copy per env would hold E
    # copies of the policy (2.4 GB at 4096 envs) and run E tiny matmuls.
    own = own_pair_score(sc.critic_net, c.critic, sc.pairs, c.obs, c.actions)
    return _own_head_only(own, ex.head), ex, {}


def _sample(sc: Scorer, c: Candidates, ex: ExploreState, key: jax.Array):
    K, E = c.actions.shape[:2]
    head = jax.random.randint(key, (E,), 0, K)
    return _own_head_only(jnp.zeros(c.actions.shape[:-1]), head), ex, {}


RULES: dict[str, ActingRule] = {
    "tide": ActingRule(_tide, lambda cfg: cfg.num_particles,
                       "argmax of mean_k Q_k + beta_t Delta_traj over all heads' candidates"),
    "ucb": ActingRule(_ucb, lambda cfg: cfg.num_particles,
                      "argmax of mean_k Q_k + ucb_beta std_k Q_k over all heads' candidates"),
    "thompson": ActingRule(_thompson, lambda cfg: cfg.num_particles,
                           "each env's episode head: the best of its N by its pair-min Q"),
    "best_of_n": ActingRule(_best_of_n, lambda cfg: cfg.num_particles,
                            "argmax over all heads' candidates, each by its head's pair-min Q"),
    "sample": ActingRule(_sample, lambda cfg: 1,
                         "one draw of a head chosen uniformly per env and step"),
}


# ---------------------------------------------------------------- evaluation
EVAL_REDUCTIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "mean": lambda q: q.mean(0),
    "min": lambda q: q.min(0),
}


def eval_reduction(cfg: ESACConfig) -> str:
    """cfg.eval_reduce with 'auto' resolved: 'min' at K = 1 (SDAC's rule: the min of its twin
    critics), 'mean' over the K critics at K >= 2 (ESAC's rule)."""
    if cfg.eval_reduce != "auto":
        return cfg.eval_reduce
    return "min" if cfg.num_heads == 1 else "mean"


def eval_score(cfg: ESACConfig, q: jax.Array) -> jax.Array:
    """The deterministic rule's score of pooled candidates: q (C, K, E, N) -> (K, E, N)."""
    return EVAL_REDUCTIONS[eval_reduction(cfg)](q)
