"""One act step and one update step of ESAC / SDAC / SAC, as pure functions over pytrees."""
from __future__ import annotations

from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import optax

from esac_mjx import exploration as xp
from esac_mjx import losses
from esac_mjx.backbones import gaussian, make_generative, sample_heads
from esac_mjx.config import ESACConfig
from esac_mjx.networks import (init_stacked, make_critic_net, make_policy_net, policy_optimizer,
                               tie_policy_init)

Params = Any


@flax.struct.dataclass
class AgentState:
    policy: Params          # stacked, leading axis K
    policy_target: Params   # drives the environment (generative backbones)
    critic: Params          # stacked, leading axis C = max(K, 2)
    critic_target: Params
    log_alpha: jax.Array
    policy_opt: Any
    critic_opt: Any
    alpha_opt: Any


@flax.struct.dataclass
class ExploreState:
    ring: xp.TideRing
    head: jax.Array  # (E,) Thompson head of each env, redrawn at episode start


class Batch(NamedTuple):
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array


def polyak(target: Params, online: Params, tau: float) -> Params:
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


class Agent:
    """Static description (config, networks, optimizers); every method is a pure function."""

    def __init__(self, cfg: ESACConfig, obs_dim: int, action_dim: int, total_updates: int):
        self.cfg, self.obs_dim, self.action_dim = cfg, obs_dim, action_dim
        self.gaussian = cfg.backbone == "gaussian"
        self.policy_net = make_policy_net(cfg, action_dim)
        self.critic_net = make_critic_net(cfg)
        self.gen = None if self.gaussian else make_generative(cfg)
        self.pairs = losses.critic_pairs(cfg)

        def adam(steps: int) -> optax.GradientTransformation:
            return optax.adam(optax.linear_schedule(cfg.lr, cfg.lr_final, max(int(steps), 1)))

        self.critic_tx = adam(total_updates)
        self.policy_tx = policy_optimizer(cfg, adam(total_updates // cfg.policy_delay))
        self.alpha_tx = optax.adam(cfg.alpha_lr)
        self.target_entropy = cfg.target_entropy_scale * action_dim

    # ------------------------------------------------------------------ init
    def init(self, key: jax.Array) -> AgentState:
        cfg = self.cfg
        kp, kc = jax.random.split(key)
        s = jnp.zeros((1, self.obs_dim))
        a = jnp.zeros((1, self.action_dim))
        if self.gaussian:
            policy = init_stacked(self.policy_net, kp, cfg.num_heads, s)
        else:
            policy = init_stacked(self.policy_net, kp, cfg.num_heads, a, jnp.zeros((1,)), s)
            policy = tie_policy_init(cfg, policy)
        critic = init_stacked(self.critic_net, kc, cfg.num_critics, s, a)
        log_alpha = jnp.asarray(jnp.log(cfg.init_alpha), jnp.float32)
        return AgentState(policy, policy, critic, critic, log_alpha, self.policy_tx.init(policy),
                          self.critic_tx.init(critic), self.alpha_tx.init(log_alpha))

    def init_explore(self, key: jax.Array, num_envs: int) -> ExploreState:
        return ExploreState(xp.TideRing.create(self.cfg.tide_window),
                            jax.random.randint(key, (num_envs,), 0, self.cfg.num_heads))

    # ------------------------------------------------------------------ acting
    def _candidates(self, policy: Params, obs: jax.Array, key: jax.Array, n: int):
        E = obs.shape[0]
        s = jnp.broadcast_to(obs[:, None], (E, n, self.obs_dim))
        return sample_heads(self.gen, self.policy_net, policy, s, key, (E, n, self.action_dim))

    def _noise(self, a: jax.Array, log_alpha: jax.Array, key: jax.Array) -> jax.Array:
        std = self.cfg.noise_scale * jnp.exp(log_alpha)
        return jnp.clip(a + std * jax.random.normal(key, a.shape), -1.0, 1.0)

    def act(self, st: AgentState, ex: ExploreState, obs: jax.Array, key: jax.Array):
        """Exploration action for every env: (E, obs) -> (E, d), new ExploreState, info."""
        cfg = self.cfg
        k_c, k_n = jax.random.split(key)
        info: dict[str, jax.Array] = {}
        if self.gaussian:
            mean, log_std = jax.vmap(self.policy_net.apply, in_axes=(0, None))(st.policy, obs)
            a, _ = gaussian.sample(mean[0], log_std[0], k_c)
            return a, ex, info
        policy = st.policy_target
        if cfg.exploration in ("thompson", "sample"):
            E = obs.shape[0]
            head = ex.head if cfg.exploration == "thompson" else jax.random.randint(
                jax.random.fold_in(k_c, 1), (E,), 0, cfg.num_heads)
            # Every head's chains on every env, then each env keeps its own head's: K x the acting
            # FLOPs in large batched matmuls, where gathering one parameter copy per env would
            # hold E copies of the policy (2.4 GB at 4096 envs) and run E tiny matmuls.
            N = cfg.num_particles if cfg.exploration == "thompson" else 1
            cands, _ = self._candidates(policy, obs, k_c, N)              # (K, E, N, d)
            mine = cands[head, jnp.arange(E)]                            # (E, N, d)
            if N == 1:
                a = mine[:, 0]
            else:
                score = xp.own_pair_score(self.critic_net, st.critic, self.pairs, obs, cands)
                best = jnp.argmax(score[head, jnp.arange(E)], axis=-1)    # (E,)
                a = mine[jnp.arange(E), best]
            return self._noise(a, st.log_alpha, k_n), ex, info
        cands, traj = self._candidates(policy, obs, k_c, cfg.num_particles)   # (K, E, N, d)
        if cfg.exploration == "best_of_n":
            score = xp.own_pair_score(self.critic_net, st.critic, self.pairs, obs, cands)
        else:
            q = xp.all_q(self.critic_net, st.critic, obs, cands)                # (C, K, E, N)
            if cfg.exploration == "ucb":
                score = xp.ucb_score(q, cfg.ucb_beta)
            else:
                preds = xp.cross_head_predictions(self.policy_net, policy, traj, obs)
                score, ring, info = xp.tide_score(q, preds, ex.ring, cfg.tide_beta0)
                ex = ex.replace(ring=ring)
        a = xp.pick(cands, score)
        return self._noise(a, st.log_alpha, k_n), ex, info

    def deterministic_action(self, policy: Params, critic: Params, obs: jax.Array,
                             key: jax.Array) -> jax.Array:
        """Evaluation: all heads' candidates pooled, argmax of mean_k Q_k, no noise, no bonus."""
        if self.gaussian:
            mean, _ = jax.vmap(self.policy_net.apply, in_axes=(0, None))(policy, obs)
            return gaussian.mode(mean[0])
        cands, _ = self._candidates(policy, obs, key, self.cfg.eval_candidates)
        return xp.pick(cands, xp.all_q(self.critic_net, critic, obs, cands).mean(0))

    def acting_policy(self, st: AgentState) -> Params:
        return st.policy if self.gaussian else st.policy_target

    # ------------------------------------------------------------------ updates
    def _next_action(self, st: AgentState, s2: jax.Array, key: jax.Array):
        """a' for the TD target (and SAC's log pi(a'|s'), else zeros)."""
        k_c, k_n = jax.random.split(key)
        if self.gaussian:
            mean, log_std = jax.vmap(self.policy_net.apply, in_axes=(0, None))(st.policy, s2)
            return gaussian.sample(mean[0], log_std[0], k_c)
        head0 = losses.take_heads(st.policy, jnp.arange(1))
        cands, _ = self._candidates(head0, s2, k_c, self.cfg.num_particles)
        a = losses.best_of_n(self.critic_net, st.critic, jnp.asarray([0, 1]), s2, cands[0])
        return self._noise(a, st.log_alpha, k_n), jnp.zeros(s2.shape[0])

    def critic_step(self, st: AgentState, b: Batch, key: jax.Array):
        cfg = self.cfg
        k_a, k_m = jax.random.split(key)
        a2, logp2 = self._next_action(st, b.next_obs, k_a)
        q2 = jax.vmap(self.critic_net.apply, in_axes=(0, None, None))(st.critic_target, b.next_obs, a2)
        if self.gaussian:
            q2 = q2 - jnp.exp(st.log_alpha) * logp2[None]
        subset = losses.redq_subset(k_m, cfg.num_critics, cfg.redq_subset)
        y = jax.lax.stop_gradient(losses.redq_target(q2, subset, b.reward, b.terminal,
                                                     cfg.reward_scale, cfg.gamma))
        (loss, q), g = jax.value_and_grad(losses.critic_loss, has_aux=True)(
            st.critic, self.critic_net, b.obs, b.action, y)
        upd, opt = self.critic_tx.update(g, st.critic_opt, st.critic)
        st = st.replace(critic=optax.apply_updates(st.critic, upd), critic_opt=opt)
        return st, {"critic_loss": loss / cfg.num_critics, "q_mean": q.mean(), "target_mean": y.mean()}

    def policy_step(self, st: AgentState, b: Batch, key: jax.Array):
        """Policy update followed by the Polyak step of target policies and critics."""
        cfg = self.cfg
        alpha = jnp.exp(st.log_alpha)
        if self.gaussian:
            fn = lambda p: losses.sac_actor_loss(p, policy_net=self.policy_net, critic_net=self.critic_net,
                                                 critic_params=st.critic, s=b.obs, alpha=alpha, key=key)
            (loss, logp), g = jax.value_and_grad(fn, has_aux=True)(st.policy)
            info = {"log_prob": logp.mean()}
        else:
            fn = lambda p: losses.generative_policy_loss(
                p, cfg=cfg, gen=self.gen, policy_net=self.policy_net, critic_net=self.critic_net,
                critic_params=st.critic, s=b.obs, alpha=alpha, key=key)
            (loss, aux), g = jax.value_and_grad(fn, has_aux=True)(st.policy)
            info = {"weight_entropy": aux["weight_entropy"]}
        upd, opt = self.policy_tx.update(g, st.policy_opt, st.policy)
        policy = optax.apply_updates(st.policy, upd)
        st = st.replace(policy=policy, policy_opt=opt,
                        critic_target=polyak(st.critic_target, st.critic, cfg.tau))
        if not self.gaussian:
            st = st.replace(policy_target=polyak(st.policy_target, policy, cfg.tau))
        return st, {"policy_loss": loss, **info}

    def alpha_step(self, st: AgentState, b: Batch, key: jax.Array):
        if self.gaussian:
            mean, log_std = jax.vmap(self.policy_net.apply, in_axes=(0, None))(st.policy, b.obs)
            entropy = -jax.lax.stop_gradient(gaussian.sample(mean[0], log_std[0], key)[1]).mean()
        else:
            entropy = None
        def fn(log_alpha):
            h = entropy if entropy is not None else losses.noise_entropy(
                log_alpha, self.action_dim, self.cfg.noise_scale)
            return losses.alpha_loss(log_alpha, h, self.target_entropy)
        loss, g = jax.value_and_grad(fn)(st.log_alpha)
        upd, opt = self.alpha_tx.update(g, st.alpha_opt, st.log_alpha)
        return st.replace(log_alpha=optax.apply_updates(st.log_alpha, upd), alpha_opt=opt), {"alpha_loss": loss}
