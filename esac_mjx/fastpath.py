"""`fast_path`: the fastest measured way to compute a config, chosen for the device it trains on.

On a Hopper GPU (compute capability 9.x) the no-gradient sampling chains and critic reads run the
Mosaic kernels: bf16 operands (f32 accumulation), Mish on approximate exp2 / rsqrt, each flow chain
in one launch, the critic reads fused (benchmarks/RESULTS.md: 3.12x the tf32 default at 5 seeds on
an H100). Each kernel is taken only where the config's sizes allow it. 'auto' takes it for the
flow backbone, whose learning-curve parity run passed (campaign cells 23 and 24); the diffusion
backbone and every config off a Hopper GPU train as set ('on' takes the kernels for diffusion
too). The resolved config is what the trainer builds; the one asked for (with
its fast_path) is what a run directory records, so a run resumed on other hardware resolves again
for that hardware.
"""
from __future__ import annotations

from typing import Any

from esac_mjx.config import MOSAIC_PRECISIONS, ESACConfig, mosaic_hidden_ok


def is_hopper(device: Any) -> bool:
    """Whether `device` (a jax.Device) is a Hopper GPU, the Mosaic kernels' target."""
    if getattr(device, "platform", "") != "gpu":
        return False
    cc = str(getattr(device, "compute_capability", "") or "")
    if cc:
        return cc.split(".")[0] == "9"
    kind = str(getattr(device, "device_kind", ""))
    return any(name in kind for name in ("H100", "H200", "H800", "H20", "GH200"))


def check(cfg: ESACConfig, hopper: bool) -> None:
    """ValueError where fast_path='on' meets a device that is not a Hopper GPU."""
    if cfg.fast_path == "on" and not hopper:
        raise ValueError("fast_path='on' runs Hopper GPU kernels and this device is not one; use "
                         "fast_path='auto' (the kernels where they run) or 'off'")


def resolve(cfg: ESACConfig, hopper: bool, obs_dim: int, action_dim: int) -> ESACConfig:
    """`cfg` as it trains on a device that is (`hopper`) or is not a Hopper GPU: with fast_path
    'on' (or 'auto', for the flow backbone) on a Hopper GPU, the fastest measured path's fields
    where the sizes allow them; otherwise `cfg`. ValueError for 'on' anywhere else."""
    check(cfg, hopper)
    if cfg.fast_path == "off" or not hopper:
        return cfg
    if cfg.fast_path == "auto" and cfg.backbone != "flow":
        return cfg  # the learning-curve parity run covered the flow backbone only ('on' opts in)
    if cfg.backbone == "gaussian" or cfg.activation != "mish" or not mosaic_hidden_ok(cfg.hidden):
        return cfg  # nothing the kernels compute (no chains, or nets they do not take)
    # bf16 operands (the kernels' own); a precision the kernels take as it is (bf16_act: the XLA
    # parts beside them hold bf16 activations, a stated departure) is kept.
    precision = cfg.precision if cfg.precision in MOSAIC_PRECISIONS else "bf16"
    out = cfg.replace(precision=precision, fused_sampling=True, fused_kernel="mosaic_approx",
                      hoist_first_layer=False)
    if mosaic_hidden_ok(cfg.critic_hidden):
        out = out.replace(fused_critic=True)
    if cfg.backbone == "flow" and cfg.prior_scale == 0 and _chain_fits(cfg, obs_dim, action_dim):
        out = out.replace(fused_chain=True)
    return out.validate()


def _chain_fits(cfg: ESACConfig, obs_dim: int, action_dim: int) -> bool:
    from esac_mjx import kernels_chain
    try:
        kernels_chain.check_dims(obs_dim, action_dim, cfg.time_embed_dim)
    except ValueError:
        return False
    return True
