"""Build an SPI policy from a checkpoint folder, with clear errors on mismatch."""

from __future__ import annotations

from pathlib import Path

import torch

from scvla.checkpoint import load_weights
from scvla.errors import ScvlaError
from scvla.policies.spi import SPIPolicy, SPIPolicyModel
from scvla.runfolder.checkpoint_info import SPI_BASE, CheckpointInfo, describe


def load_model(folder: str | Path, device: str | torch.device = "cpu") -> tuple[SPIPolicyModel, CheckpointInfo]:
    """The checkpoint's model in eval mode on `device` (`scvla.runtime.resolve_device`)."""
    info = describe(folder, (SPI_BASE,))
    model = SPIPolicyModel(info.spi.policy, info.spi.normalizer, info.spi.instructions)
    load_weights(folder, model)
    return model.to(device).eval(), info


def load_policy(folder: str | Path, task: str, obs_mode: str | None = None, seed: int = 0,
                noise_scale: float = 1.0, device: str | torch.device = "cpu") -> SPIPolicy:
    model, info = load_model(folder, device)
    if obs_mode is not None and obs_mode != info.obs_mode:
        raise ScvlaError(f"{folder} was trained with obs mode {info.obs_mode!r}, not {obs_mode!r}: "
                         f"evaluate with --obs {info.obs_mode}")
    return SPIPolicy(model, task, seed=seed, noise_scale=noise_scale)
