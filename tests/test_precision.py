"""The `precision` switch computes the same function as a float64 numpy MLP, within its
tolerance."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from esac_mjx import presets
from esac_mjx.networks import MLP, CriticNet, make_policy_net

HIDDEN = (64, 48)


def _numpy_mlp(params, x):
    """float64 reference of MLP with Mish, reading the flax parameter tree."""
    layers = params["params"]
    names = sorted(layers, key=lambda n: int(n.split("_")[-1]))
    h = np.asarray(x, np.float64)
    for i, n in enumerate(names):
        h = (h @ np.asarray(layers[n]["kernel"], np.float64)
             + np.asarray(layers[n]["bias"], np.float64))
        if i < len(names) - 1:
            h = h * np.tanh(np.log1p(np.exp(h)))
    return h


@pytest.fixture(scope="module")
def mlp_case():
    x = jax.random.normal(jax.random.PRNGKey(0), (32, 20))
    params = MLP(HIDDEN, 6, "mish", "float32").init(jax.random.PRNGKey(1), x)
    return x, params, _numpy_mlp(params, x)


@pytest.mark.parametrize("precision,rtol",
                         [("float32", 1e-5), ("tf32", 1e-5), ("bf16", 3e-2), ("bf16_act", 5e-2)])
def test_mlp_precision_matches_float64(mlp_case, precision, rtol):
    x, params, ref = mlp_case
    out = MLP(HIDDEN, 6, "mish", precision).apply(params, x)
    assert out.dtype == jnp.float32
    err = np.abs(np.asarray(out, np.float64) - ref).max() / np.abs(ref).max()
    assert err < rtol, (precision, err)


def test_bf16_really_rounds_operands(mlp_case):
    x, params, ref = mlp_case
    f32 = np.asarray(MLP(HIDDEN, 6, "mish", "float32").apply(params, x), np.float64)
    bf = np.asarray(MLP(HIDDEN, 6, "mish", "bf16").apply(params, x), np.float64)
    # bf16 keeps 8 mantissa bits: its error against float64 must be far above float32's.
    assert np.abs(bf - ref).max() > 100 * np.abs(f32 - ref).max()


def test_bf16_act_keeps_hidden_activations_in_bf16(mlp_case):
    """bf16_act rounds the hidden activations too (bf16 only the operands), yet outputs f32."""
    x, params, ref = mlp_case
    bf = np.asarray(MLP(HIDDEN, 6, "mish", "bf16").apply(params, x), np.float64)
    act = MLP(HIDDEN, 6, "mish", "bf16_act").apply(params, x)
    assert act.dtype == jnp.float32
    assert not np.array_equal(np.asarray(act, np.float64), bf)
    def layer_dtypes(prec):
        _, inter = MLP(HIDDEN, 6, "mish", prec).apply(params, x, capture_intermediates=True)
        return [inter["intermediates"][f"Dense_{i}"]["__call__"][0].dtype
                for i in range(len(HIDDEN) + 1)]
    assert layer_dtypes("bf16_act") == [jnp.bfloat16, jnp.bfloat16, jnp.float32]
    assert layer_dtypes("bf16") == [jnp.float32] * 3


def test_precision_keeps_parameter_tree():
    cfg = presets.get("quick")
    s, a = jnp.ones((3, 4)), jnp.ones((3, 2))
    trees = []
    for prec in ("float32", "tf32", "bf16", "bf16_act"):
        c = cfg.replace(precision=prec)
        # traced, not run: the same tree's shapes and dtypes without dozens of eager compiles
        pol = jax.eval_shape(make_policy_net(c, 2).init, jax.random.PRNGKey(0), a,
                             jnp.zeros((3,)), s)
        cri = jax.eval_shape(CriticNet(c.critic_hidden, c.activation, prec).init,
                             jax.random.PRNGKey(0), s, a)
        trees.append(jax.tree_util.tree_map(lambda p: (p.shape, p.dtype), (pol, cri)))
    assert trees[0] == trees[1] == trees[2] == trees[3]


def test_unknown_precision_is_rejected():
    with pytest.raises(ValueError, match="precision='fp8'.*float32"):
        presets.get("quick", precision="fp8").validate()
