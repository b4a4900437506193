"""Regenerate the golden tensors of tests/test_golden.py (run only when a change of numbers is intended):

    .venv/bin/python -m tests.golden.make_golden

Each case builds a component from a fixed seed at toy size, runs it once on fixed inputs, and stores
inputs and outputs in tests/golden/<case>.safetensors. The test re-runs the same code and compares.
"""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import save_file

HERE = Path(__file__).parent


def dit_case() -> dict[str, torch.Tensor]:
    """The tiny DiT: one training loss (fixed noise and time) and one 4-step sample (fixed noise)."""
    from scvla.models.dit import DiT, DiTConfig

    torch.manual_seed(0)
    cfg = DiTConfig.preset("tiny")
    model = DiT(cfg).eval()
    g = torch.Generator().manual_seed(1)
    B = 3
    batch = {
        "obs_tokens": torch.randn(B, 4, cfg.obs_token_dim, generator=g),
        "state": torch.randn(B, cfg.state_dim, generator=g),
        "action": 0.5 * torch.randn(B, cfg.action_horizon, cfg.action_dim, generator=g),
        "progress": torch.rand(B, 1, generator=g),
        "delta_state": 0.5 * torch.randn(B, cfg.ds_dim, generator=g),
        "noise": torch.randn(B, cfg.action_horizon, cfg.action_dim, generator=g),
        "tau": torch.rand(B, generator=g),
    }
    with torch.no_grad():
        losses = model.loss(batch)
        noise = torch.randn(B, cfg.action_horizon, cfg.action_dim, generator=g)
        out = model.sample(batch["obs_tokens"], batch["state"], noise=noise)
    res = {f"in.{k}": v for k, v in batch.items()} | {"in.sample_noise": noise}
    res |= {f"loss.{k}": v.reshape(1) for k, v in losses.items()}
    res |= {f"sample.{k}": v for k, v in out.items() if v is not None}
    return res


def sac_case() -> dict[str, torch.Tensor]:
    """One SAC update of the tiny agent on a fixed batch: its losses and the actor's new weights."""
    from scvla.rl import SACAgent, sac_config_for
    from scvla.rl.replay import Batch

    agent = SACAgent(sac_config_for("PlaceSphere-v1", "tiny"))
    g = torch.Generator().manual_seed(2)
    B = 16
    batch = Batch(obs=torch.randn(B, 16, generator=g), a_base=torch.rand(B, 7, generator=g) * 2 - 1,
                  a_res=torch.rand(B, 7, generator=g) * 1.8 - 0.9, reward=torch.randn(B, generator=g),
                  next_obs=torch.randn(B, 16, generator=g), a_base_next=torch.rand(B, 7, generator=g) * 2 - 1,
                  terminated=(torch.rand(B, generator=g) < 0.2).float(), lam=torch.full((B,), 0.01))
    stats = agent.update(batch, lam=0.01)
    res = {f"in.{k}": getattr(batch, k) for k in Batch.__dataclass_fields__ if getattr(batch, k) is not None}
    res |= {f"stat.{k}": torch.tensor([v]) for k, v in stats.items()}
    res |= {f"actor.{k}": v for k, v in agent.actor.state_dict().items()}
    return res


CASES = {"dit_tiny": dit_case, "sac_update_tiny": sac_case}


if __name__ == "__main__":
    torch.set_num_threads(1)
    for name, fn in CASES.items():
        tensors = {k: v.detach().contiguous() for k, v in fn().items()}
        save_file(tensors, str(HERE / f"{name}.safetensors"))
        print(f"{name}: {len(tensors)} tensors -> {HERE / name}.safetensors")
