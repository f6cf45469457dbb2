"""One act step and one update step of ESAC / SDAC / SAC, as pure functions over pytrees. What
differs between the policy classes lives in their actor (`esac_mjx.actors`); the losses are
built in one place (`make_losses`), in the manner of Brax's `sac.losses.make_losses`."""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import optax

from esac_mjx import losses, validation
from esac_mjx.actors import Actor, make_actor, polyak
from esac_mjx.config import ESACConfig
from esac_mjx.critics import critic_pairs, read_all
from esac_mjx.exploration import ExploreState
from esac_mjx.networks import (
    init_stacked,
    make_critic_net,
    make_policy_net,
    policy_optimizer,
    tie_policy_init,
)
from esac_mjx.types import AgentState, Batch, Params, PolicyParams

__all__ = ["Agent", "AgentState", "Batch", "ExploreState", "make_losses", "polyak"]

Metrics = dict[str, jax.Array]
# (params being differentiated, agent state, batch, key) -> (loss, metrics)
LossFn = Callable[[Params, AgentState, Batch, jax.Array], tuple[jax.Array, Metrics]]


def make_losses(cfg: ESACConfig, actor: Actor, critic_net: Any, target_entropy: float
                ) -> tuple[LossFn, LossFn, LossFn]:
    """(critic_loss, actor_loss, alpha_loss) of one update, each differentiable in its first
    argument; the agent state supplies everything else (targets, the other params)."""

    def critic_loss(critic: Params, st: AgentState, b: Batch, key: jax.Array):
        """Sum over critics of the MSE to the REDQ target: y = reward_scale r + gamma (1 - term)
        min over a random subset of target critics of (Q'(s', a') - alpha log pi(a' | s'))."""
        k_next, k_subset = jax.random.split(key)
        with jax.named_scope("target"):  # the scope names a part in profiles (benchmarks.trace)
            a2, logp2 = actor.next_action(st, b.next_obs, k_next)
            q2 = read_all(critic_net, st.critic_target, b.next_obs, a2)
        q2 = q2 - jnp.exp(st.log_alpha) * logp2[None]
        subset = losses.redq_subset(k_subset, cfg.num_critics, cfg.redq_subset)
        y = jax.lax.stop_gradient(losses.redq_target(q2, subset, b.reward, b.terminal,
                                                     cfg.reward_scale, cfg.gamma))
        loss, q = losses.critic_loss(critic, critic_net, b.obs, b.action, y)
        return loss, {"critic_loss": loss / cfg.num_critics, "q_mean": q.mean(),
                      "target_mean": y.mean(),
                      "target_pessimism": losses.target_pessimism(q2, subset, b.terminal,
                                                                  cfg.gamma)}

    def actor_loss(policy: Params, st: AgentState, b: Batch, key: jax.Array):
        loss, info = actor.policy_loss(policy, st.critic, b.obs, jnp.exp(st.log_alpha), key)
        return loss, {"policy_loss": loss, **info}

    def alpha_loss(log_alpha: jax.Array, st: AgentState, b: Batch, key: jax.Array):
        entropy = actor.entropy(st.policy, log_alpha, b.obs, key)
        loss = losses.alpha_loss(log_alpha, entropy, target_entropy)
        return loss, {"alpha_loss": loss}

    return critic_loss, actor_loss, alpha_loss


def gradient_update(loss_fn: LossFn, tx: optax.GradientTransformation) -> Callable:
    """(params, opt_state, *args) -> (new params, new opt_state, metrics): one optimizer step on
    loss_fn(params, *args) (Brax's gradients.gradient_update_fn, without the pmap)."""
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)

    def update(params: Params, opt_state: Any, *args: Any):
        (_, metrics), g = grad_fn(params, *args)
        upd, opt_state = tx.update(g, opt_state, params)
        return optax.apply_updates(params, upd), opt_state, metrics

    return update


class Agent:
    """Static description (config, networks, optimizers); every method is a pure function."""

    def __init__(self, cfg: ESACConfig, obs_dim: int, action_dim: int, total_updates: int):
        self.cfg, self.obs_dim, self.action_dim = cfg, obs_dim, action_dim
        validation.check_env_dims(cfg, obs_dim, action_dim)  # before anything compiles
        self.policy_net = make_policy_net(cfg, action_dim)
        self.critic_net = make_critic_net(cfg)
        self.pairs = critic_pairs(cfg)
        self.actor = make_actor(cfg, self.policy_net, self.critic_net, self.pairs, action_dim)
        # For readers that report per policy class (diagnostics): the backbone, or None.
        self.gen = getattr(self.actor, "gen", None)
        self.gaussian = self.gen is None

        def adam(steps: int) -> optax.GradientTransformation:
            tx = optax.adam(optax.linear_schedule(cfg.lr, cfg.lr_final, max(int(steps), 1)))
            return optax.flatten(tx) if cfg.flat_optimizer else tx

        self.critic_tx = adam(total_updates)
        self.policy_tx = policy_optimizer(cfg, adam(total_updates // cfg.policy_delay))
        self.alpha_tx = optax.adam(cfg.alpha_lr)
        self.target_entropy = cfg.target_entropy_scale * action_dim
        critic_loss, actor_loss, alpha_loss = make_losses(cfg, self.actor, self.critic_net,
                                                          self.target_entropy)
        self._critic_update = gradient_update(critic_loss, self.critic_tx)
        self._policy_update = gradient_update(actor_loss, self.policy_tx)
        self._alpha_update = gradient_update(alpha_loss, self.alpha_tx)

    # ------------------------------------------------------------------ init
    def init(self, key: jax.Array) -> AgentState:
        kp, kc = jax.random.split(key)
        policy = tie_policy_init(self.cfg, self.actor.init(kp, self.obs_dim))
        critic = init_stacked(self.critic_net, kc, self.cfg.num_critics,
                              jnp.zeros((1, self.obs_dim)), jnp.zeros((1, self.action_dim)))
        log_alpha = jnp.asarray(jnp.log(self.cfg.init_alpha), jnp.float32)
        return AgentState(policy, policy, critic, critic, log_alpha, self.policy_tx.init(policy),
                          self.critic_tx.init(critic), self.alpha_tx.init(log_alpha))

    def init_explore(self, key: jax.Array, num_envs: int) -> ExploreState:
        return ExploreState.create(self.cfg, key, num_envs)

    # ------------------------------------------------------------------ acting
    def acting_policy(self, st: AgentState) -> Params:
        return self.actor.acting_policy(st)

    def policy_params(self, st: AgentState) -> PolicyParams:
        """What acting reads (and `train` returns): acting heads, critics, log_alpha."""
        return {"policy": self.acting_policy(st), "critic": st.critic, "log_alpha": st.log_alpha}

    @jax.named_scope("act")
    def act(self, st: AgentState, ex: ExploreState, obs: jax.Array, key: jax.Array):
        """Exploration action for every env: (E, obs) -> (E, d), new ExploreState, info."""
        return self.actor.act(self.policy_params(st), ex, obs, key)

    def explore_action(self, params: PolicyParams, obs: jax.Array, key: jax.Array) -> jax.Array:
        """Training's acting rule without carried state: a fresh ExploreState per call, i.e. an
        empty TIDE ring (rho = 0, so TIDE scores by mean_k Q_k with no bonus, as at training's
        first decision) and Thompson heads drawn anew for every observation."""
        k_state, k_act = jax.random.split(key)
        ex = self.init_explore(k_state, obs.shape[0])
        return self.actor.act(params, ex, obs, k_act)[0]

    def deterministic_action(self, policy: Params, critic: Params, obs: jax.Array,
                             key: jax.Array) -> jax.Array:
        """Evaluation rule: (E, obs) -> (E, d), no noise, no bonus."""
        return self.actor.deterministic_action(policy, critic, obs, key)

    # ------------------------------------------------------------------ updates
    @jax.named_scope("critic_step")
    def critic_step(self, st: AgentState, b: Batch, key: jax.Array):
        critic, opt, m = self._critic_update(st.critic, st.critic_opt, st, b, key)
        return st.replace(critic=critic, critic_opt=opt), m

    @jax.named_scope("policy_step")
    def policy_step(self, st: AgentState, b: Batch, key: jax.Array):
        """Policy update followed by the Polyak step of target policies and critics."""
        policy, opt, m = self._policy_update(st.policy, st.policy_opt, st, b, key)
        tau = self.cfg.tau
        return st.replace(policy=policy, policy_opt=opt,
                          critic_target=polyak(st.critic_target, st.critic, tau),
                          policy_target=self.actor.update_target(st.policy_target, policy, tau)), m

    @jax.named_scope("alpha_step")
    def alpha_step(self, st: AgentState, b: Batch, key: jax.Array):
        log_alpha, opt, m = self._alpha_update(st.log_alpha, st.alpha_opt, st, b, key)
        return st.replace(log_alpha=log_alpha, alpha_opt=opt), m
