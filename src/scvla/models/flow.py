"""Flow matching in the GR00T N1.5 convention: the loss pieces and the Euler sampler.

    x_tau = (1 - tau) * noise + tau * x1        tau = 0 is pure noise, tau = 1 the data
    target velocity  v* = x1 - noise            (constant along the straight path)

Training draws tau = (s - Beta(1.5, 1.0)) / s with s = 0.999, which puts most of the mass
near tau = 0 (the noisy end). Inference integrates dx/dtau = v(x, tau) from tau = 0 to 1 with
`num_steps` explicit Euler steps at tau = 0, 1/n, ..., (n-1)/n.

Everything here is model-agnostic: the DiT in `dit.py` calls these functions, and any
velocity model with the same calling convention can use them.
"""

from __future__ import annotations

from typing import Callable, Mapping, Optional

import torch
from torch import Tensor

BETA_ALPHA = 1.5  # GR00T N1.5 `noise_beta_alpha`
NOISE_S = 0.999  # GR00T N1.5 `noise_s`
NUM_TIMESTEP_BUCKETS = 1000  # GR00T N1.5 `num_timestep_buckets`


def sample_tau(
    batch_size: int,
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """Training flow times, (B,), skewed toward noise: tau = (0.999 - Beta(1.5, 1)) / 0.999.

    Beta(a, 1) has CDF x**a, so it is drawn exactly by inverse transform, u ** (1 / a) with
    u ~ U(0, 1); unlike `torch.distributions.Beta` this honours `generator`. GR00T's formula
    reaches down to -0.001/0.999; that sliver is clamped to 0 so that x_tau stays a convex
    mix (GR00T's `int(tau * 1000)` bucket maps it to 0 as well).
    """
    u = torch.rand(batch_size, generator=generator, device=device, dtype=dtype)
    s = u.pow(1.0 / BETA_ALPHA)  # ~ Beta(1.5, 1.0)
    return ((NOISE_S - s) / NOISE_S).clamp_(0.0, 1.0)  # (B,)


def discretize_tau(tau: Tensor, num_buckets: int = NUM_TIMESTEP_BUCKETS) -> Tensor:
    """GR00T's integer timestep: int(tau * 1000), clamped to [0, num_buckets - 1]. (B,) long."""
    return (tau * num_buckets).long().clamp_(0, num_buckets - 1)


def interpolate(noise: Tensor, x1: Tensor, tau: Tensor) -> Tensor:
    """x_tau = (1 - tau) * noise + tau * x1, with tau (B,) broadcast over the trailing dims."""
    t = tau.reshape(tau.shape[0], *([1] * (x1.dim() - 1)))
    return (1.0 - t) * noise + t * x1


def target_velocity(noise: Tensor, x1: Tensor) -> Tensor:
    """The flow-matching regression target d x_tau / d tau = x1 - noise."""
    return x1 - noise


def masked_mse(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean squared error over the valid entries.

    pred, target: (B, T, D); mask: (B, T) with 1 for real chunk steps and 0 for the padding
    after an episode's end (or None for all valid). The mean runs over valid (step, dim)
    entries, as GR00T's `(mse * mask).sum() / mask.sum()` with a per-dim mask.
    """
    se = (pred - target).square()  # (B, T, D)
    if mask is None:
        return se.mean()
    m = mask.to(se.dtype).unsqueeze(-1)  # (B, T, 1)
    denom = (m.sum() * se.shape[-1]).clamp_min(1.0)
    return (se * m).sum() / denom


def euler_integrate(
    velocity_fn: Callable[[Mapping[str, Tensor], int, float], Mapping[str, Optional[Tensor]]],
    x0: Mapping[str, Tensor],
    num_steps: int,
) -> dict[str, Tensor]:
    """Integrate several flows jointly from tau = 0 (noise x0) to tau = 1.

    x0 maps names to noise tensors; `velocity_fn(x, i, tau)` is called at step i with
    tau = i / num_steps and returns a velocity for each name (extra keys are ignored); each
    step moves by dt = 1 / num_steps.
    """
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    dt = 1.0 / num_steps
    x = dict(x0)
    for i in range(num_steps):
        v = velocity_fn(x, i, i * dt)
        x = {k: xk + dt * v[k] for k, xk in x.items()}
    return x
