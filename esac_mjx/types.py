"""Data types shared across layers (replay, actors, agent, trainer), so none imports another's
module for a type."""
from __future__ import annotations

from typing import Any, NamedTuple

import flax.struct
import jax

Params = Any
# What acting reads, as `train` returns it and `make_policy` takes it: {"policy": the heads that
# act, stacked on a leading K axis; "critic": the C critics, stacked; "log_alpha": scalar}.
PolicyParams = dict[str, Params]


class Batch(NamedTuple):
    """A replay minibatch; every field has a leading batch axis B."""
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array   # 1 where the task ended the episode: the TD target does not bootstrap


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
