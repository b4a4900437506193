"""Models: the DiT action head (dit.py), flow matching (flow.py), observation encoders (encoders.py), and the base
policy's architecture built from them (policy_config.py: `PolicyConfig`)."""

from scvla.models.dit import DIT_PRESETS, DiT, DiTConfig
from scvla.models.encoders import (
    HFBackboneEncoder,
    LanguageEncoder,
    ObservationEncoder,
    RGBEncoder,
    StateEncoder,
)

__all__ = [
    "DIT_PRESETS",
    "DiT",
    "DiTConfig",
    "HFBackboneEncoder",
    "LanguageEncoder",
    "ObservationEncoder",
    "RGBEncoder",
    "StateEncoder",
]
