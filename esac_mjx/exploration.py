"""Acting rules over pooled candidates: best-of-N, Thompson, UCB and TIDE (trajectory-integrated
disagreement with its running-correlation gate), plus the deterministic evaluation rule."""
from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp

from esac_mjx.backbones import Trajectory
from esac_mjx.losses import pair_min_q
from esac_mjx.networks import CriticNet, PolicyNet, policy_forward

Params = Any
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
    return jnp.stack([n, x.sum(1), y.sum(1), (x * x).sum(1), (y * y).sum(1), (x * y).sum(1)], axis=1)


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
    def create(window: int) -> "TideRing":
        return TideRing(jnp.zeros((window, NUM_STATS), jnp.float32), jnp.zeros((), jnp.int32))

    def rho(self) -> jax.Array:
        return pearson_from_totals(self.stats.sum(axis=0))

    def push(self, rows: jax.Array) -> "TideRing":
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


def all_q(critic_net: CriticNet, critic_params: Params, s: jax.Array, cands: jax.Array) -> jax.Array:
    """Every critic on every candidate: s (E, obs), cands (K, E, N, d) -> (C, K, E, N)."""
    sb = jnp.broadcast_to(s[None, :, None], cands.shape[:-1] + s.shape[-1:])
    return jax.vmap(critic_net.apply, in_axes=(0, None, None))(critic_params, sb, cands)


def own_pair_score(critic_net: CriticNet, critic_params: Params, pairs: jax.Array, s: jax.Array,
                   cands: jax.Array) -> jax.Array:
    """Each candidate scored by its own head's pair-min q_k: (K, E, N)."""
    sb = jnp.broadcast_to(s[None, :, None], cands.shape[:-1] + s.shape[-1:])
    return pair_min_q(critic_net, critic_params, pairs, sb, cands)


def ucb_score(q: jax.Array, beta: float) -> jax.Array:
    return q.mean(0) + beta * q.std(0)


def cross_head_predictions(policy_net: PolicyNet, policy_params: Params, traj: Trajectory,
                           s: jax.Array) -> jax.Array:
    """All K heads' predictions on every candidate's saved chain inputs: (K_eval, K_cand, P, E, N, d).
    The diagonal (a head on its own chain) is re-used from the chain; only the K(K-1) off-diagonal
    blocks are computed, in one batched call."""
    K = traj.x.shape[0]
    offs = jnp.arange(1, K)
    cand_of = (jnp.arange(K)[:, None] + offs[None]) % K                 # (K, K-1)
    x_off = traj.x[cand_of]                                             # (K, K-1, P, E, N, d)
    t = jnp.broadcast_to(traj.time[0][None, :, None, None], x_off.shape[1:-1])  # (K-1, P, E, N)
    sb = jnp.broadcast_to(s[None, None, :, None], x_off.shape[1:-1] + s.shape[-1:])
    fwd = lambda p, x, t, s: policy_forward(policy_net, p, x, t, s)
    off = jax.vmap(fwd, in_axes=(0, 0, None, None))(policy_params, x_off, t, sb)
    ext = jnp.concatenate([traj.pred[:, None], off], axis=1)            # ext[h, j]: head h on cand (h+j)%K
    idx = (jnp.arange(K)[None, :] - jnp.arange(K)[:, None]) % K         # full[h, c] = ext[h, (c-h)%K]
    return ext[jnp.arange(K)[:, None], idx]


def tide_score(q: jax.Array, preds: jax.Array, ring: TideRing, beta0: float
               ) -> tuple[jax.Array, TideRing, dict[str, jax.Array]]:
    """Score = Qbar + beta_t Delta_traj with beta_t = beta0 max(0, rho_t); rho_t from the ring before
    this step's decisions are pushed. Returns (score, new ring, info)."""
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
