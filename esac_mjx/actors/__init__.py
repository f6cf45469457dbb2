"""Actors: each policy class behind one interface (`base.Actor`). Members import `base`, never
this package's namespace."""
from __future__ import annotations

import flax.linen as nn
import jax

from esac_mjx.actors.base import Actor, polyak
from esac_mjx.actors.gaussian import GaussianActor
from esac_mjx.actors.generative import GenerativeActor
from esac_mjx.backbones import make_generative
from esac_mjx.config import ESACConfig
from esac_mjx.networks import CriticNet

__all__ = ["Actor", "GaussianActor", "GenerativeActor", "make_actor", "polyak"]


def make_actor(cfg: ESACConfig, policy_net: nn.Module, critic_net: CriticNet, pairs: jax.Array,
               action_dim: int) -> Actor:
    if cfg.backbone == "gaussian":
        return GaussianActor(cfg, policy_net, critic_net, action_dim)
    return GenerativeActor(cfg, make_generative(cfg), policy_net, critic_net, pairs, action_dim)
