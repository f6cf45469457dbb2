"""Work on a second GPU stream: `update_stream` runs the lagged updates as one call there, beside
the env step on the default stream (XLA's explicit stream annotation)."""
from __future__ import annotations

import contextlib
from collections.abc import Callable

import jax

# XLA honours the annotation only with this flag, read once when jax starts its GPU backend.
STREAM_FLAG = "--xla_gpu_experimental_stream_annotation=true"


def on_stream(fn: Callable, stream: int) -> Callable:
    """`fn` as one call on GPU stream `stream` (0: `fn` itself, inlined on the default stream).
    XLA then runs it beside whatever it does not depend on; on a CPU the call runs as is. Its
    body is traced with no compute type, so the annotation sits on the one call alone
    (`_unannotated`: that was the cause of XLA's compile abort on the GPU). Its outputs leave
    through an optimization barrier, added for that abort when an input passed through to an
    output was the suspect; kept until a GPU run shows whether the call compiles without it."""
    if stream == 0:
        return fn

    def barred(*args):
        with _unannotated():
            return jax.lax.optimization_barrier(fn(*args))

    from jax.experimental import compute_on as co
    kind, space = f"gpu_stream:{stream}", _device_space()
    # jax 0.10 names the function form compute_on2 (compute_on is a context manager); 0.11
    # calls it compute_on
    wrap = getattr(co, "compute_on2", co.compute_on)
    return wrap(barred, compute_type=kind, out_memory_spaces=space)


@contextlib.contextmanager
def _unannotated():
    """Trace with no compute type. compute_on traces its function under its own, so every op
    inside carries the stream annotation, nested calls (jnp's jitted helpers) included; XLA's
    stream pass clears the annotation inside the annotated call but not inside the calls it
    holds, makes each of those a stream call of its own and aborts on one that returns its
    parameter (jax 0.11, H100: "cannot remove instruction: parameter")."""
    from jax._src import config
    state = getattr(config, "compute_on_context_manager", None)
    if state is None:  # a layout without the per-op compute type: nothing to clear
        yield
        return
    prev = state.swap_local(None)
    try:
        yield
    finally:
        state.set_local(prev)


def _device_space():
    """The device memory space compute_on's outputs live in (jax.memory.Space where jax has it)."""
    space = getattr(getattr(jax, "memory", None), "Space", None)
    if space is None:  # older layouts: the core enum jax.memory re-exports
        from jax._src import core
        space = core.MemorySpace
    return space.Device
