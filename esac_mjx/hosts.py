"""Multi-process (multi-host) runs: one JAX process per host, the seed axis sharded over every
device of every host, the same code path as one host. Launch one process per host with

    esac-train ... --coordinator HOST0:PORT --num-processes N --process-id I   # or
    esac-train ... --distributed        # SLURM / Open MPI / TPU: jax.distributed auto-detects

Seeds never communicate, so results do not depend on how many hosts or devices hold them."""
from __future__ import annotations

from typing import Any

import jax
import numpy as np


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> None:
    """jax.distributed.initialize before any computation; explicit arguments, or none at all for
    the cluster auto-detection. CPU processes need gloo for their cross-process reductions."""
    given = [coordinator is not None, num_processes is not None, process_id is not None]
    if any(given) and not all(given):
        raise ValueError("multi-process runs need all of coordinator, num_processes and process_id "
                         f"(got coordinator={coordinator!r}, num_processes={num_processes!r}, "
                         f"process_id={process_id!r}), or none of them for auto-detection")
    if num_processes is not None and not 0 <= process_id < num_processes:
        raise ValueError(f"process_id={process_id} must lie in [0, num_processes={num_processes})")
    try:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except Exception:  # older/newer jax without the option: CPU multi-process then unsupported
        pass
    jax.distributed.initialize(coordinator, num_processes, process_id)


def is_main() -> bool:
    """Only process 0 writes run directories, logs and plots."""
    return jax.process_index() == 0


def to_host(tree: Any) -> Any:
    """Fetch a (possibly multi-host sharded) pytree as numpy on every process. A collective when
    there are several processes: every process must call it at the same point."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    def one(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable or x.is_fully_replicated:
            return np.asarray(jax.device_get(x) if isinstance(x, jax.Array) else x)
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return jax.tree_util.tree_map(one, tree)


def seed_sharding(num_seeds: int, devices: list | None = None) -> jax.sharding.NamedSharding:
    """Shard the leading seed axis over a 1-D mesh. Seeds never communicate, so each device runs
    its own seeds and results do not depend on the device count. Uses the largest device count
    that divides num_seeds (saying so when that leaves devices idle)."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = list(devices if devices is not None else jax.devices())
    n = max(d for d in range(1, len(devices) + 1) if num_seeds % d == 0)
    if n < len(devices):
        print(f"[esac-mjx] note: num_seeds={num_seeds} is not a multiple of the {len(devices)} "
              f"devices; sharding the seeds over {n} of them")
    return NamedSharding(Mesh(np.asarray(devices[:n]), ("seed",)), PartitionSpec("seed"))
