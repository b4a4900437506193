"""The SC-VLA base policy's architecture (`PolicyConfig`), beside the model it configures.

A checkpoint records it (config.json's "policy"); `scvla.runfolder.checkpoint_info` reads it back and
`scvla.policies.spi.SPIPolicyModel` builds the encoders and DiT it describes. It imports nothing above the models.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from scvla import checks
from scvla.errors import ScvlaError
from scvla.models.dit import DIT_PRESETS, DiTConfig

Ablation = Literal["full", "no_ds", "no_progress", "no_both"]
ABLATIONS: dict[str, tuple[bool, bool]] = {  # (use_progress, use_delta_state)
    "full": (True, True),
    "no_ds": (True, False),
    "no_progress": (False, True),
    "no_both": (False, False),  # the plain flow-matching DiT: our "GR00T N1.5" row
}


@dataclass(frozen=True)
class PolicyConfig:
    """The base policy's architecture (the DiT part is a named preset plus overrides)."""

    dit_preset: str | None = None
    """DiT size: 'tiny' (tests), 'cpu', 'paper' (1536 x 16, for GPUs); default: the one named like train-base's
    --budget (so `--budget paper` trains the paper's DiT), 'cpu' outside training."""
    ablation: Ablation = "full"
    """SPI queries: 'full' (progress + delta-state), 'no_ds', 'no_progress', 'no_both'."""
    spi_mode: Literal["regression", "flow"] = "regression"
    """'regression' (paper: MSE heads) or 'flow' (reference code: flow-matched with the actions)."""
    depth: int | None = None
    """Override the preset's number of blocks."""
    width: int | None = None
    """Override the preset's width (obs token size follows)."""
    dropout: float | None = None
    """Override the preset's dropout (attention and MLP outputs, training only; 'cpu' has none, 'paper' 0.2)."""
    obs_encoders: tuple[str, ...] = ("state",)
    """Observation token sources: any of 'state', 'rgb', 'language'."""
    state_tokens: int = 4
    """Tokens made from the state vector."""
    num_views: int = 2
    lambda_prog: float = 0.1
    lambda_ds: float = 0.1

    def __post_init__(self):
        if self.dit_preset is not None and self.dit_preset not in DIT_PRESETS:
            raise ScvlaError(f"--policy.dit-preset {self.dit_preset!r} is unknown: use one of {sorted(DIT_PRESETS)}")
        checks.one_of("--policy.ablation", self.ablation, list(ABLATIONS))
        checks.one_of("--policy.spi-mode", self.spi_mode, ["regression", "flow"])
        bad = [e for e in self.obs_encoders if e not in ("state", "rgb", "language")]
        if bad or not self.obs_encoders:
            raise ScvlaError(f"--policy.obs-encoders {' '.join(self.obs_encoders)!r}: use a non-empty subset of "
                             "state, rgb, language")
        checks.at_least("--policy.depth", self.depth, 1)
        checks.at_least("--policy.width", self.width, 1)
        if self.dropout is not None and not 0.0 <= self.dropout < 1.0:
            raise ScvlaError(f"--policy.dropout {self.dropout}: use a probability in [0, 1)")
        checks.at_least("--policy.state-tokens", self.state_tokens, 1)
        checks.at_least("--policy.num-views", self.num_views, 1)
        checks.at_least("--policy.lambda-prog", self.lambda_prog, 0.0)
        checks.at_least("--policy.lambda-ds", self.lambda_ds, 0.0)
        try:
            self.dit_config()
        except ValueError as e:  # name the options as typed where they are ours
            msg = str(e).replace("DiTConfig.width=", "--policy.width ").replace("DiTConfig.depth=", "--policy.depth ")
            raise ScvlaError(msg) from None

    def dit_config(self, state_dim: int = 8) -> DiTConfig:
        over = dict(depth=self.depth, width=self.width, dropout=self.dropout)
        over = {k: v for k, v in over.items() if v is not None}
        if "width" in over:
            over["obs_token_dim"] = over["width"]
        use_p, use_ds = ABLATIONS[self.ablation]
        return DiTConfig.preset(self.dit_preset or "cpu", use_progress=use_p, use_delta_state=use_ds, spi_mode=self.spi_mode,
                                state_dim=state_dim, lambda_prog=self.lambda_prog, lambda_ds=self.lambda_ds, **over)


__all__ = ["ABLATIONS", "Ablation", "PolicyConfig"]
