"""Build an SPI policy from a checkpoint folder, with clear errors on mismatch."""

from __future__ import annotations

from pathlib import Path

from scvla.checkpoint import META, load_weights, read_meta, require
from scvla.data.dataset import Normalizer
from scvla.errors import ScvlaError
from scvla.policies.spi import PolicyConfig, SPIPolicy, SPIPolicyModel


def load_model(folder: str | Path) -> tuple[SPIPolicyModel, dict]:
    meta = read_meta(folder)
    if meta.get("kind") != "spi_base":
        raise ScvlaError(f"{folder} is a {meta.get('kind')!r} checkpoint, not an SPI base policy")
    require(folder, meta, policy=dict, normalizer=dict, instructions=list, obs_mode=str)
    path = Path(folder) / META
    try:
        cfg = PolicyConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in meta["policy"].items()})
    except (TypeError, ScvlaError) as e:  # unknown or bad architecture entries
        raise ScvlaError(f"{path}: 'policy' does not describe an SPI policy ({e}); use another checkpoint or "
                         "re-train") from None
    try:
        normalizer = Normalizer.from_dict(meta["normalizer"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ScvlaError(f"{path}: 'normalizer' is incomplete or malformed ({type(e).__name__}: {e}); use another "
                         "checkpoint or re-train") from None
    model = SPIPolicyModel(cfg, normalizer, meta["instructions"])
    load_weights(folder, model)
    return model.eval(), meta


def load_policy(folder: str | Path, task: str, obs_mode: str | None = None, seed: int = 0) -> SPIPolicy:
    model, meta = load_model(folder)
    if obs_mode is not None and obs_mode != meta["obs_mode"]:
        raise ScvlaError(f"{folder} was trained with obs mode {meta['obs_mode']!r}, not {obs_mode!r}: "
                         f"evaluate with --obs {meta['obs_mode']}")
    return SPIPolicy(model, task, seed=seed)
