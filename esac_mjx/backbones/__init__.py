"""Generative backbones share one interface (`Generative`, in `base`); the Gaussian SAC actor's
tanh-Gaussian stands apart (`gaussian`). Members import `base`, never this package's namespace."""
from __future__ import annotations

from collections.abc import Callable

from esac_mjx.backbones import diffusion, flow, gaussian
from esac_mjx.backbones.base import (
    ChainNet,
    Generative,
    PredictFn,
    Trajectory,
    hoisted_chain,
    plain_chain,
    sample_heads,
    tide_indices,
)
from esac_mjx.config import ESACConfig

__all__ = ["ChainNet", "Generative", "PredictFn", "Trajectory", "gaussian", "hoisted_chain",
           "make_generative", "plain_chain", "sample_heads", "tide_indices"]

GENERATIVE: dict[str, Callable[[ESACConfig], Generative]] = {
    "diffusion": diffusion.make,
    "flow": flow.make,
}


def make_generative(cfg: ESACConfig) -> Generative:
    if cfg.backbone not in GENERATIVE:
        raise ValueError(f"backbone={cfg.backbone!r} is not generative; allowed: "
                         f"{list(GENERATIVE)}")
    return GENERATIVE[cfg.backbone](cfg)
