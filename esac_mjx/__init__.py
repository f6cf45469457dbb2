"""esac-mjx: Ensemble Soft Actor-Critic with TIDE exploration, end to end on the accelerator."""
from esac_mjx import presets
from esac_mjx.config import ESACConfig
from esac_mjx.loop import train
from esac_mjx.policy import seed_slice
from esac_mjx.train import make_train

__all__ = ["ESACConfig", "presets", "make_train", "seed_slice", "train"]
__version__ = "0.1.0"
