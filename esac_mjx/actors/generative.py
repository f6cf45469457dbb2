"""ESAC / SDAC's actor: K diffusion or flow heads that act through a rule of
`exploration.RULES` over their pooled candidates, plus Gaussian exploration noise."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from esac_mjx import exploration as xp
from esac_mjx import losses
from esac_mjx.actors.base import polyak
from esac_mjx.backbones import Generative, Trajectory, sample_heads
from esac_mjx.config import ESACConfig
from esac_mjx.critics import all_q, best_of_n, take_heads
from esac_mjx.networks import CriticNet, PolicyNet, init_stacked
from esac_mjx.types import AgentState, Params, PolicyParams


class GenerativeActor:
    """The target heads act and are evaluated; the online heads learn and draw the TD target's
    a'. Entropy is that of the exploration noise N(0, (noise_scale alpha)^2 I)."""

    cheap_entropy = True  # a function of log_alpha alone

    def __init__(self, cfg: ESACConfig, gen: Generative, policy_net: PolicyNet,
                 critic_net: CriticNet, pairs: jax.Array, action_dim: int):
        self.cfg, self.gen, self.policy_net, self.critic_net = cfg, gen, policy_net, critic_net
        self.pairs, self.action_dim = pairs, action_dim
        self.rule = xp.RULES[cfg.exploration]
        self.scorer = xp.Scorer(cfg, policy_net, critic_net, pairs)

    def candidates(self, policy: Params, obs: jax.Array, key: jax.Array, n: int
                   ) -> tuple[jax.Array, Trajectory]:
        """n draws of every head at every observation: (K, E, n, d) and their Trajectory."""
        # obs[:, None] broadcasts over the n draws (sample_heads): one state row per env
        return sample_heads(self.gen, self.policy_net, policy, obs[:, None], key,
                            (obs.shape[0], n, self.action_dim))

    def noise(self, a: jax.Array, log_alpha: jax.Array, key: jax.Array) -> jax.Array:
        return xp.exploration_noise(a, log_alpha, self.cfg.noise_scale, key)

    def init(self, key: jax.Array, obs_dim: int) -> Params:
        a, t, s = jnp.zeros((1, self.action_dim)), jnp.zeros((1,)), jnp.zeros((1, obs_dim))
        return init_stacked(self.policy_net, key, self.cfg.num_heads, a, t, s)

    def acting_policy(self, st: AgentState) -> Params:
        return st.policy_target

    def act(self, params: PolicyParams, ex: xp.ExploreState, obs: jax.Array, key: jax.Array):
        """The configured rule's pick among every head's candidates, plus noise. Chains, noise
        and the rule each get their own key of split(key, 3)."""
        k_chain, k_noise, k_rule = jax.random.split(key, 3)
        with jax.named_scope("act_chains"):  # parts' names in profiles (benchmarks.trace)
            cands, traj = self.candidates(params["policy"], obs, k_chain,
                                          self.rule.num_candidates(self.cfg))
        c = xp.Candidates(obs, cands, traj, params["policy"], params["critic"])
        with jax.named_scope("act_score"):
            score, ex, info = self.rule.score(self.scorer, c, ex, k_rule)
        return self.noise(xp.pick(cands, score), params["log_alpha"], k_noise), ex, info

    def deterministic_action(self, policy: Params, critic: Params, obs: jax.Array,
                             key: jax.Array) -> jax.Array:
        """All heads' eval_candidates pooled, argmax of the critics' mean or min Q
        (exploration.eval_score), no noise, no bonus."""
        cands, _ = self.candidates(policy, obs, key, self.cfg.eval_candidates)
        return xp.pick(cands, xp.eval_score(self.cfg, all_q(self.critic_net, critic, obs, cands)))

    def next_action(self, st: AgentState, s2: jax.Array, key: jax.Array):
        """Online head 0's best of N by min(Q_0, Q_1), plus noise; log-density zeros."""
        k_chain, k_noise = jax.random.split(key)
        head0 = take_heads(st.policy, jnp.arange(1))
        cands, _ = self.candidates(head0, s2, k_chain, self.cfg.num_particles)
        a = best_of_n(self.critic_net, st.critic, jnp.asarray([0, 1]), s2, cands[0])
        return self.noise(a, st.log_alpha, k_noise), jnp.zeros(s2.shape[0])

    def policy_loss(self, policy: Params, critic: Params, s: jax.Array, alpha: jax.Array,
                    key: jax.Array):
        loss, aux = losses.generative_policy_loss(
            policy, cfg=self.cfg, gen=self.gen, policy_net=self.policy_net,
            critic_net=self.critic_net, critic_params=critic, s=s, alpha=alpha, key=key)
        return loss, {k: aux[k] for k in ("weight_entropy", "candidate_std",
                                          "candidate_saturation")}

    def entropy(self, policy: Params, log_alpha: jax.Array, s: jax.Array,
                key: jax.Array) -> jax.Array:
        return losses.noise_entropy(log_alpha, self.action_dim, self.cfg.noise_scale)

    def update_target(self, policy_target: Params, policy: Params, tau: float) -> Params:
        return polyak(policy_target, policy, tau)
