"""The interface every actor (policy class) implements for the agent."""
from __future__ import annotations

from typing import Protocol

import flax.linen as nn
import jax

from esac_mjx.exploration import ExploreState
from esac_mjx.types import AgentState, Params, PolicyParams


def polyak(target: Params, online: Params, tau: float) -> Params:
    """(1 - tau) target + tau online, written t + tau (o - t) so that leaves equal in both (a
    prior's fixed weights) stay bit for bit the same."""
    return jax.tree_util.tree_map(lambda t, o: t + tau * (o - t), target, online)


class Actor(Protocol):
    """One policy class: how it initialises, acts, evaluates, bootstraps, learns and measures its
    entropy. Every method is a pure function of its arguments; policy params carry a leading
    head axis K."""

    policy_net: nn.Module
    # Whether `entropy` costs next to nothing (no policy samples): the trainer then computes the
    # delayed temperature step every update and keeps it where due, with no conditional.
    cheap_entropy: bool

    def init(self, key: jax.Array, obs_dim: int) -> Params:
        """K independently initialised heads, stacked."""

    def acting_policy(self, st: AgentState) -> Params:
        """The heads that act and are evaluated (the target heads of generative actors)."""

    def act(self, params: PolicyParams, ex: ExploreState, obs: jax.Array, key: jax.Array
            ) -> tuple[jax.Array, ExploreState, dict[str, jax.Array]]:
        """Training's exploration action for every env: obs (E, obs) -> (E, d), the new
        exploration state and per-step info."""

    def deterministic_action(self, policy: Params, critic: Params, obs: jax.Array,
                             key: jax.Array) -> jax.Array:
        """The evaluation rule: obs (E, obs) -> (E, d), no exploration noise or bonus."""

    def next_action(self, st: AgentState, s2: jax.Array, key: jax.Array
                    ) -> tuple[jax.Array, jax.Array]:
        """a' for the TD target and log pi(a' | s') (zeros where the actor has no density:
        the target then carries no entropy term)."""

    def policy_loss(self, policy: Params, critic: Params, s: jax.Array, alpha: jax.Array,
                    key: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
        """(loss, metrics) on a batch of states, differentiable in `policy`."""

    def entropy(self, policy: Params, log_alpha: jax.Array, s: jax.Array,
                key: jax.Array) -> jax.Array:
        """The entropy the temperature steers towards the target entropy."""

    def update_target(self, policy_target: Params, policy: Params, tau: float) -> Params:
        """The target heads after a policy update."""
