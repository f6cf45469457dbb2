"""SAC's actor: one tanh-squashed Gaussian head, acting by a draw, evaluating its mean."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from esac_mjx import losses
from esac_mjx.backbones import gaussian
from esac_mjx.config import ESACConfig
from esac_mjx.exploration import ExploreState
from esac_mjx.networks import CriticNet, init_stacked
from esac_mjx.networks import GaussianActor as GaussianNet
from esac_mjx.types import AgentState, Params, PolicyParams


class GaussianActor:
    """Acts with the online head (SAC keeps no target policy); its TD target is soft."""

    cheap_entropy = False  # -E log pi over sampled actions

    def __init__(self, cfg: ESACConfig, policy_net: GaussianNet, critic_net: CriticNet,
                 action_dim: int):
        self.cfg, self.policy_net, self.critic_net = cfg, policy_net, critic_net
        self.action_dim = action_dim

    def _dist(self, policy: Params, s: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean, log_std = jax.vmap(self.policy_net.apply, in_axes=(0, None))(policy, s)
        return mean[0], log_std[0]

    def init(self, key: jax.Array, obs_dim: int) -> Params:
        return init_stacked(self.policy_net, key, self.cfg.num_heads, jnp.zeros((1, obs_dim)))

    def acting_policy(self, st: AgentState) -> Params:
        return st.policy

    def act(self, params: PolicyParams, ex: ExploreState, obs: jax.Array, key: jax.Array):
        # The first of split(key): the key the generative actors' chains get.
        k_draw, _ = jax.random.split(key)
        a, _ = gaussian.sample(*self._dist(params["policy"], obs), k_draw)
        return a, ex, {}

    def deterministic_action(self, policy: Params, critic: Params, obs: jax.Array,
                             key: jax.Array) -> jax.Array:
        return gaussian.mode(self._dist(policy, obs)[0])

    def next_action(self, st: AgentState, s2: jax.Array, key: jax.Array):
        k_draw, _ = jax.random.split(key)
        return gaussian.sample(*self._dist(st.policy, s2), k_draw)

    def policy_loss(self, policy: Params, critic: Params, s: jax.Array, alpha: jax.Array,
                    key: jax.Array):
        loss, logp = losses.sac_actor_loss(policy, policy_net=self.policy_net,
                                           critic_net=self.critic_net, critic_params=critic,
                                           s=s, alpha=alpha, key=key)
        return loss, {"log_prob": logp.mean()}

    def entropy(self, policy: Params, log_alpha: jax.Array, s: jax.Array,
                key: jax.Array) -> jax.Array:
        """-E[log pi(a | s)], one reparameterised draw per state (no gradient)."""
        logp = gaussian.sample(*self._dist(policy, s), key)[1]
        return -jax.lax.stop_gradient(logp).mean()

    def update_target(self, policy_target: Params, policy: Params, tau: float) -> Params:
        return policy_target
