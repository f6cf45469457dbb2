"""mish_grad="closed_form": Mish's forward bit for bit, its derivative against a float64
reference, the arrays a layer saves for its backward pass, and the field reaching every net."""
from __future__ import annotations

import contextlib
import io

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.ad_checkpoint import print_saved_residuals
from numpy_reference import rng

from esac_mjx import activations, networks, presets
from esac_mjx.agent import Agent
from esac_mjx.config import EXECUTION_ONLY, ESACConfig

OBS, ACT = 5, 3


def np_mish_grad(x: np.ndarray) -> np.ndarray:
    """d/dx x tanh(softplus(x)) in float64, softplus in its overflow-free form."""
    x = np.asarray(x, np.float64)
    sp = np.maximum(x, 0.0) + np.log1p(np.exp(-np.abs(x)))
    th = np.tanh(sp)
    return th + x * (1.0 - th * th) / (1.0 + np.exp(-x))


def _inputs(dtype) -> jax.Array:
    r = rng(3)
    x = np.concatenate([r.normal(size=4000) * 3, r.uniform(-30, 30, size=1000),
                        [0.0, -0.0, 1e-8, -1e-8, 20.0, -20.0, 80.0, -80.0]])
    return jnp.asarray(x, dtype)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_closed_form_mish_forward_is_autodiffs_and_its_gradient_the_float64_one(dtype):
    plain, closed = networks.activation("mish"), activations.mish_closed_form
    x = _inputs(dtype)
    np.testing.assert_array_equal(np.asarray(closed(x)), np.asarray(plain(x)))
    grad = lambda f: jax.vmap(jax.grad(lambda v: f(v)))(x)  # noqa: E731
    want = np_mish_grad(np.asarray(x, np.float64))
    got, auto = (np.asarray(grad(f), np.float64) for f in (closed, plain))
    # float32: 1 - tanh^2 near tanh = 1 carries tanh's own rounding, in autodiff's rule too
    tol, same = (1e-5, 1e-6) if dtype == jnp.float32 else (2e-2, 2e-2)
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol)
    np.testing.assert_allclose(got, auto, rtol=same, atol=same)
    assert np.all(np.isfinite(got))


def _saved_arrays(act_name: str) -> int:
    """How many (rows, width) arrays two Mish layers keep for their backward pass."""
    f = networks.activation(act_name)
    w = [jnp.full((32, 32), 0.01)] * 2
    x = jnp.ones((64, 32))

    def loss(w, x):
        for wi in w:
            x = f(x @ wi)
        return jnp.sum(x ** 2)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        print_saved_residuals(loss, w, x)
    return sum("f32[64,32]" in line and "from the argument" not in line
               for line in out.getvalue().splitlines())


def test_closed_form_mish_saves_one_array_a_layer_besides_its_output():
    """Two layers: each one's derivative and each one's output (the next op's backward reads
    it); autodiff keeps the pre-activation, softplus's, tanh's and their products' too."""
    auto, closed = _saved_arrays("mish"), _saved_arrays("mish_closed_form")
    assert closed == 2 * 2, closed
    assert auto >= closed + 2 * 3, (auto, closed)


def test_mish_grad_reaches_every_net_and_is_checked():
    cfg = presets.get("quick", mish_grad="closed_form")
    net = networks.make_policy_net(cfg, ACT)
    assert (net.act, net.temb_act) == ("mish_closed_form", "mish_closed_form")
    assert networks.make_critic_net(cfg).act == "mish_closed_form"
    sac = presets.get("quick_sac", mish_grad="closed_form")
    assert networks.make_policy_net(sac, ACT).act == networks.net_activation(sac)
    plain = networks.make_policy_net(presets.get("quick"), ACT)
    assert (plain.act, plain.temb_act) == ("mish", "mish")
    relu = presets.get("quick", activation="relu", mish_grad="closed_form")
    assert (networks.make_policy_net(relu, ACT).act,
            networks.make_policy_net(relu, ACT).temb_act) == ("relu", "mish_closed_form")
    assert "mish_grad" in EXECUTION_ONLY and ESACConfig().mish_grad == "autodiff"
    with pytest.raises(ValueError, match=r"mish_grad='exact' is not allowed.*autodiff"):
        presets.get("quick", mish_grad="exact")


@pytest.mark.parametrize("mode", ["policy", "reverse"])
def test_policy_and_critic_gradients_with_the_closed_form_equal_autodiffs(mode):
    """The policy loss (its fit through every Mish, the time embedding's too) and the critic
    loss from the same key and state: the same values, gradients to float32 rounding."""
    cfg = ESACConfig(hidden=(16, 16), critic_hidden=(16, 16), precision="float32",
                     policy_candidates=mode, num_mc=6, num_particles=4, denoise_steps=3)
    r = rng(9)
    s = jnp.asarray(r.normal(size=(5, OBS)), jnp.float32)
    a = jnp.asarray(r.uniform(-1, 1, size=(5, ACT)), jnp.float32)
    agents = [Agent(cfg.replace(mish_grad=g), OBS, ACT, 100) for g in ("autodiff", "closed_form")]
    # jitted: run op by op, the loss and its gradient dispatch (and compile) hundreds of ops
    st = jax.jit(agents[0].init)(jax.random.PRNGKey(3))
    key, y = jax.random.PRNGKey(4), jnp.asarray(r.normal(size=(5,)), jnp.float32)
    outs = []
    for ag in agents:
        pol = jax.value_and_grad(lambda p, g=ag: g.actor.policy_loss(p, st.critic, s, 0.3, key)[0])
        cri = jax.value_and_grad(lambda c, g=ag: jnp.sum(
            (jax.vmap(lambda ci: g.critic_net.apply(ci, s, a))(c) - y) ** 2))
        outs.append(jax.device_get((jax.jit(pol)(st.policy), jax.jit(cri)(st.critic))))
    for got, want in zip(jax.tree_util.tree_leaves(outs[1]), jax.tree_util.tree_leaves(outs[0])):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)
