"""Ensemble-diversity diagnostics on a fixed probe batch (docs/algorithm.md; paper Fig. 2, 4, 7).

Every function is pure JAX on arrays with a leading member axis (K heads or C critics), so it jits
and vmaps over a leading seed axis. The member count is a static shape, so the K = 1 cases are
handled by Python branches that return the metric's value for a single member (cosine 1, every
distance / std 0) instead of a NaN from an empty mean over pairs.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np

from esac_mjx import exploration as xp
from esac_mjx.networks import trained_params

if TYPE_CHECKING:  # agent's side of the import order
    from esac_mjx.agent import Agent, AgentState

Params = Any
_EPS = 1e-12  # floor of norms in denominators: an all-zero output makes a ratio 0, never NaN


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Static index arrays of all unordered pairs i < j of n members."""
    i, j = np.triu_indices(n, k=1)
    return i, j


def head_cosine(actions: jax.Array, state_mean: bool = False) -> jax.Array:
    """Off-diagonal mean of C_kj = cos(a_k, a_j) (paper Fig. 4). actions (K, B, d): head k's mean
    action in each probe state. By default a_k is the whole (B*d) vector of head k's mean actions
    over the probe states (flattened over states and dims), so heads that agree on average but
    differ state by state still count as different. state_mean=True instead takes the paper's
    literal a_k = mean over the B states (a d-vector). Defined as 1.0 for K = 1 (one head is
    trivially collapsed onto itself); a zero vector has cosine 0 with everything."""
    K = actions.shape[0]
    if K < 2:
        return jnp.ones((), actions.dtype)
    v = actions.mean(axis=1) if state_mean else actions.reshape(K, -1)
    u = v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), _EPS)
    i, j = _pairs(K)
    # C is symmetric, so the mean over k < j equals the mean over all k != j.
    return jnp.mean(jnp.sum(u[i] * u[j], axis=-1))


def function_distance(outputs: jax.Array) -> jax.Array:
    """outputs (K, B, d) of every head on the SAME inputs -> mean over pairs k < j of
    mean_B ||o_k - o_j||_2, divided by mean_{k,B} ||o_k||_2 (paper Fig. 2: distance relative to a
    single head's output magnitude, so it is comparable across tasks and training time)."""
    K = outputs.shape[0]
    if K < 2:
        return jnp.zeros((), outputs.dtype)
    i, j = _pairs(K)
    num = jnp.mean(jnp.linalg.norm(outputs[i] - outputs[j], axis=-1))
    den = jnp.mean(jnp.linalg.norm(outputs, axis=-1))
    return num / jnp.maximum(den, _EPS)


def param_distance(stacked_params: Params) -> jax.Array:
    """Mean over pairs k < j of ||theta_k - theta_j||_2 over all leaves, divided by mean_k
    ||theta_k||_2 (paper Fig. 2 right). Differences are taken explicitly per leaf rather than via a
    Gram matrix, so identical heads give exactly 0 (no float32 cancellation)."""
    leaves = jax.tree_util.tree_leaves(stacked_params)
    K = leaves[0].shape[0]
    if K < 2:
        return jnp.zeros((), leaves[0].dtype)
    i, j = _pairs(K)
    flat = [x.reshape(K, -1) for x in leaves]
    d2 = sum(jnp.sum((x[i] - x[j]) ** 2, axis=-1) for x in flat)  # (num_pairs,)
    n2 = sum(jnp.sum(x**2, axis=-1) for x in flat)                 # (K,)
    return jnp.mean(jnp.sqrt(d2)) / jnp.maximum(jnp.mean(jnp.sqrt(n2)), _EPS)


def action_std_per_dim(actions: jax.Array) -> jax.Array:
    """actions (K, B, d) -> (d,): std over heads (ddof=0, so K = 1 gives 0 rather than NaN),
    averaged over the probe states (paper Fig. 7 top)."""
    return jnp.mean(jnp.std(actions, axis=0), axis=0)


def action_std(actions: jax.Array) -> jax.Array:
    """Scalar version of action_std_per_dim: mean over states and dims of the std over heads."""
    return jnp.mean(action_std_per_dim(actions))


def critic_distance(q: jax.Array) -> jax.Array:
    """q (C, B) critics' outputs on the probe (s, a) -> mean over pairs of RMS_B(q_i - q_j), i.e.
    pairwise L2 distance / sqrt(B) so the value does not depend on the probe size (Fig. 7
    bottom)."""
    C = q.shape[0]
    if C < 2:
        return jnp.zeros((), q.dtype)
    i, j = _pairs(C)
    return jnp.mean(jnp.sqrt(jnp.mean((q[i] - q[j]) ** 2, axis=-1)))


def _sample_common_noise(agent, policy: Params, s: jax.Array, key: jax.Array,
                         shape: tuple[int, ...]):
    """backbones.sample_heads, but every head's chain uses the SAME key (common random numbers):
    head-to-head differences in actions then come from the heads' functions, not from each head
    drawing different noise, so identical heads give identical actions (cosine 1, std 0)."""
    def one(p):
        return agent.gen.sample(lambda x, t, ss: agent.policy_net.apply(p, x, t, ss), s, key, shape)
    return jax.vmap(one)(policy)                     # (K, *shape), Trajectory (K, P, ...)


def probe_diagnostics(agent: Agent, agent_state: AgentState, probe_obs: jax.Array,
                      probe_actions: jax.Array, key: jax.Array,
                      init_critic_distance: jax.Array | None = None
                      ) -> dict[str, jax.Array]:
    """All diagnostics of one seed on a probe batch: probe_obs (B, obs), probe_actions (B, d).

    Head metrics use the params that act (Agent.acting_policy: the target policy of generative
    backbones), each head drawing cfg.eval_candidates candidates per state from the same noise
    (_sample_common_noise); their mean is the head's action there. function_distance and Delta
    use every head's predictions on the pooled chain inputs of all heads' candidates
    (exploration.cross_head_predictions), so every head is evaluated on the same (x, time, s) and
    the distance measures function space, not sampling noise.
    param_distance is of the same acting params, so Fig. 2's two panels describe one network.
    Delta keys are present only for generative backbones with K >= 2 (Delta is a ddof=1 std over
    heads)."""
    cfg = agent.cfg
    pol = agent.acting_policy(agent_state)
    q = jax.vmap(agent.critic_net.apply, in_axes=(0, None, None))(
        agent_state.critic, probe_obs, probe_actions)                       # (C, B)
    out: dict[str, jax.Array] = {"diag_critic_distance": critic_distance(q)}
    if init_critic_distance is not None:
        out["diag_critic_distance_ratio"] = out["diag_critic_distance"] / jnp.maximum(
            jnp.asarray(init_critic_distance, q.dtype), _EPS)

    if agent.gaussian:
        mean, log_std = jax.vmap(agent.policy_net.apply, in_axes=(0, None))(pol, probe_obs)
        actions = jnp.tanh(mean)                                            # (K, B, d): the mode
        fn_out = jnp.concatenate([mean, log_std], axis=-1)                  # the net's outputs
        preds = None
    else:
        B, n = probe_obs.shape[0], cfg.eval_candidates
        s = jnp.broadcast_to(probe_obs[:, None], (B, n, probe_obs.shape[-1]))
        # cands (K, B, n, d); preds (K, Kc, P, B, n, d)
        cands, traj = _sample_common_noise(agent, pol, s, key, (B, n, agent.action_dim))
        actions = cands.mean(axis=2)
        preds = xp.cross_head_predictions(agent.policy_net, pol, traj, probe_obs)
        fn_out = preds.reshape(preds.shape[0], -1, preds.shape[-1])  # all heads, shared inputs

    out["diag_head_cosine"] = head_cosine(actions)
    out["diag_head_cosine_state_mean"] = head_cosine(actions, state_mean=True)  # Fig. 4's reading
    out["diag_action_std"] = action_std(actions)
    out["diag_function_distance"] = function_distance(fn_out)
    out["diag_param_distance"] = param_distance(trained_params(pol))

    if preds is not None and preds.shape[0] >= 2:
        per_point = jnp.moveaxis(preds, 2, 1)                               # (K, P, Kc, B, n, d)
        delta = xp.trajectory_disagreement(per_point).mean()
        # P index 0 is the n = 0 point (tide_points are sorted), as in exploration.tide_score.
        delta0 = xp.point_disagreement(per_point)[0].mean()
        out["diag_delta_traj"] = delta
        out["diag_delta_0"] = delta0
        out["diag_delta_ratio"] = delta / jnp.maximum(delta0, _EPS)
    return out


def nonfinite_report(metrics: dict[str, Any]) -> list[str]:
    """Names of logged float quantities (losses, Q values, alpha, returns) holding NaN/inf."""
    bad = []
    for k, v in metrics.items():
        a = np.asarray(v)
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            bad.append(k)
    return bad
