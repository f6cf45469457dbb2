"""The nets' hidden activations by name, and Mish with its gradient in closed form
(`mish_grad="closed_form"`)."""
from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from esac_mjx.config import ESACConfig


def _mish(x: jax.Array) -> jax.Array:
    return x * jnp.tanh(jax.nn.softplus(x))


@jax.custom_jvp
def mish_closed_form(x: jax.Array) -> jax.Array:
    """Mish with its derivative as one formula of x: a layer's backward pass then reads one
    saved array (the derivative) where autodiff's reads softplus', tanh's and their products'.
    The same forward; the same derivative as autodiff's chain rule, term for term."""
    return _mish(x)


@mish_closed_form.defjvp
def _mish_closed_form_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    th = jnp.tanh(jax.nn.softplus(x))
    return x * th, (th + x * (1.0 - th * th) * jax.nn.sigmoid(x)) * t


_ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "mish": _mish,
    "mish_closed_form": mish_closed_form,  # not a config name: `mish_grad` selects it
    "relu": jax.nn.relu,
    "tanh": jnp.tanh,
    "swish": jax.nn.swish,
}


def activation(name: str) -> Callable[[jax.Array], jax.Array]:
    return _ACTIVATIONS[name]


def net_activation(cfg: ESACConfig, name: str | None = None) -> str:
    """The activation the nets apply for `name` (cfg.activation by default): Mish through its
    closed-form gradient where cfg.mish_grad asks for it."""
    name = cfg.activation if name is None else name
    return "mish_closed_form" if name == "mish" and cfg.mish_grad == "closed_form" else name
