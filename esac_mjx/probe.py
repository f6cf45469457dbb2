"""Each seed's diagnostics probe batch: fixed replay transitions the ensemble diagnostics read."""
from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from esac_mjx import replay

PROBE_SIZE = 64  # transitions in each seed's diagnostics probe batch


@flax.struct.dataclass
class ProbeBatch:
    """A seed's fixed diagnostics probe: PROBE_SIZE replay transitions drawn uniformly (with
    replacement) over the slots that warm-up fills, taken from the buffer at the first learning
    iteration and kept for the rest of the run. It lives in the state, so checkpoints keep it
    (also those without the replay) and a resumed run probes the same transitions."""
    index: jax.Array    # (P,) replay slots, drawn at init
    obs: jax.Array      # (P, obs); zeros until drawn
    action: jax.Array   # (P, d)


def take_probe(probe: ProbeBatch, rb: replay.Replay, now: jax.Array | bool) -> ProbeBatch:
    """The probe's transitions from the buffer where `now` (a select, not a cond: no extra
    branch per iteration), else the probe unchanged."""
    pick = lambda new, old: jnp.where(now, new, old)
    return probe.replace(obs=pick(rb.obs[probe.index], probe.obs),
                         action=pick(rb.action[probe.index], probe.action))
