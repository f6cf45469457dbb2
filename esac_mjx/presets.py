"""Named configs: the paper's methods, all in one trainer so comparisons share envs, buffer and
loop."""
from __future__ import annotations

from typing import Any

from esac_mjx.config import ESACConfig

_PRESETS: dict[str, dict[str, Any]] = {
    # ESAC, flow-matching backbone, TIDE exploration: the paper's best and our default.
    "esac_flow": {},
    "esac_diffusion": {"backbone": "diffusion"},
    # SDAC (Ma et al. 2025): one diffusion head with twin critics, best-of-N acting.
    "sdac": {"backbone": "diffusion", "num_heads": 1, "exploration": "best_of_n",
             "bootstrap": "none"},
    # The paper's K = 1, N = 160 ablation (App. G): SDAC with 5x the candidates per decision, as
    # many as ESAC's K x N = 5 x 32 pool, so candidate count alone is compared with the ensemble.
    # N sets acting's and the TD target's a' candidates (one field in this trainer); evaluation
    # also pools 160.
    "sdac_n160": {"backbone": "diffusion", "num_heads": 1, "exploration": "best_of_n",
                  "bootstrap": "none", "num_particles": 160, "eval_candidates": 160},
    # Standard SAC (tanh-Gaussian actor, twin [256, 256] ReLU critics), same trainer.
    "sac": {
        "backbone": "gaussian", "num_heads": 1, "exploration": "sample", "bootstrap": "none",
        "hidden": (256, 256), "critic_hidden": (256, 256), "activation": "relu",
        "policy_delay": 1, "alpha_delay": 1, "alpha_lr": 3e-4, "init_alpha": 1.0,
        "reward_scale": 1.0, "lr_final": 3e-4, "target_entropy_scale": -1.0,
    },
    # esac_flow shrunk to run in minutes on a CPU: the CLI's no-flag demo and the test suite.
    # point_mass rewards are ~1 per step and its Q varies little across one state's candidate
    # actions, so reward_scale 0.2 and c = 5 leave the importance weights flat and the heads drift
    # (measured with c = 5: eval return -8.7 at 10k steps, -405 at 20k; with c = 50: -9.8 at 20k).
    # alpha starts at its equilibrium (~1) because 20k steps allow few alpha updates.
    "quick": {
        "reward_scale": 1.0, "init_alpha": 1.0, "weight_temperature": 50.0,
        "num_heads": 3, "hidden": (64, 64), "critic_hidden": (64, 64), "denoise_steps": 4,
        "num_particles": 8, "num_mc": 8, "eval_candidates": 8, "batch_size": 128,
        "buffer_size": 50_000, "warmup_steps": 1000, "alpha_delay": 25, "tide_window": 512,
    },
    "quick_sac": {
        "backbone": "gaussian", "num_heads": 1, "exploration": "sample", "bootstrap": "none",
        "hidden": (64, 64), "critic_hidden": (64, 64), "activation": "relu",
        "policy_delay": 1, "alpha_delay": 1, "alpha_lr": 3e-4, "init_alpha": 1.0,
        "reward_scale": 1.0, "lr_final": 3e-4, "target_entropy_scale": -1.0,
        "batch_size": 128, "buffer_size": 50_000, "warmup_steps": 1000,
    },
}


def names() -> list[str]:
    return list(_PRESETS)


def get(name: str, **overrides: Any) -> ESACConfig:
    """The preset `name` with `overrides` applied, validated."""
    if name not in _PRESETS:
        raise ValueError(f"unknown preset {name!r}; known presets: {names()}")
    return ESACConfig(**{**_PRESETS[name], **overrides}).validate()
