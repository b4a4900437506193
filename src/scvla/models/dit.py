"""The SC-VLA action head: a GR00T-N1.5-style flow-matching DiT with sparse world imagination.

Read top to bottom: helpers -> attention -> MLP -> block -> encoders/heads -> config -> model.

Query sequence (T tokens) that the DiT transforms, cross-attending to observation tokens:

    [ s_t | future x F | q_p | q_ds | q_a x H ]       (q_p, q_ds dropped by the ablation flags)

Even blocks cross-attend to the observation tokens, odd blocks self-attend over the query
tokens; each has an MLP, and both sub-layers are conditioned on the flow time by adaLN
(shift, scale and a zero-initialised gate, as DiT's adaLN-Zero). Actions (their velocity) are
decoded from the last block at the H action positions; progress and delta-state are read at
the q_p / q_ds positions from the output of block `spi_block` (1-based: the reference code's
`all_hidden[12]` of 16 is `spi_block=12`).

Time conditioning follows GR00T: tau in [0, 1] is bucketed as int(tau * 1000), the integer
goes through a sinusoidal embedding and an MLP (adaLN), and its width-sized sinusoid also feeds
the noisy-value encoders (GR00T's MultiEmbodimentActionEncoder, one embodiment).

Units: the model expects *normalised* state, actions and SPI targets (the dataset owns the
normalisation statistics) and returns normalised values.

Batch keys of `DiT.loss` are the DIT_* constants below; `sample` takes tensors directly.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal, Mapping, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from scvla.checks import did_you_mean
from scvla.models import flow

# The DiT's own batch keys (prefixed: the dataset's are `scvla.data.keys`, whose STATE is another thing).
DIT_OBS_TOKENS = "obs_tokens"  # (B, N, obs_token_dim) from an encoder in encoders.py
DIT_STATE = "state"  # (B, state_dim) the query's state token s_t: proprioception (the dataset's keys.PROPRIO)
DIT_ACTION = "action"  # (B, H, action_dim) the clean chunk
DIT_ACTION_MASK = "action_mask"  # (B, H) 1 = real step, 0 = padding past the episode end (optional)
DIT_PROGRESS = "progress"  # (B, 1) target p_t
DIT_DELTA_STATE = "delta_state"  # (B, ds_dim) target ds_t
DIT_SPI_MASK = "spi_mask"  # (B,) 1 = SPI targets valid (optional)
DIT_NOISE = "noise"  # optional (B, H, action_dim): fixes the flow noise (tests, reproducibility)
DIT_TAU = "tau"  # optional (B,): fixes the flow time


# ----------------------------------------------------------------------------- helpers


def sinusoidal(t: Tensor, dim: int) -> Tensor:
    """GR00T's sinusoidal encoding of (integer) timesteps: (B,) -> (B, dim) as [sin | cos]."""
    half = dim // 2
    freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000.0) / half))
    args = t.float()[:, None] * freqs[None]  # (B, half)
    return torch.cat([args.sin(), args.cos()], dim=-1)  # (B, dim)


def modulate(x: Tensor, shift: Tensor, scale1p: Tensor) -> Tensor:
    """adaLN: layer_norm(x) * (1 + scale) + shift, with `scale1p` = 1 + scale already added."""
    return torch.addcmul(shift, F.layer_norm(x, x.shape[-1:], eps=1e-6), scale1p)


# ----------------------------------------------------------------------------- layers


class Attention(nn.Module):
    """Multi-head attention; self-attention if kv_dim is None, else cross-attention."""

    def __init__(self, width: int, heads: int, kv_dim: Optional[int], dropout: float):
        super().__init__()
        self.heads, self.dropout, self.cross = heads, dropout, kv_dim is not None
        if self.cross:
            self.q = nn.Linear(width, width)
            self.kv = nn.Linear(kv_dim, 2 * width)
        else:
            self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def context_kv(self, ctx: Tensor) -> tuple[Tensor, Tensor]:
        """Keys/values of the observation tokens (computed once per chunk). 2 x (B, h, N, d)."""
        B, N, _ = ctx.shape
        kv = self.kv(ctx).view(B, N, 2, self.heads, -1).permute(2, 0, 3, 1, 4)  # (2, B, h, N, d)
        return kv[0], kv[1]

    def forward(self, x: Tensor, kv: Optional[tuple[Tensor, Tensor]] = None) -> Tensor:
        B, T, D = x.shape
        if self.cross:
            q = self.q(x).view(B, T, self.heads, -1).transpose(1, 2)  # (B, h, T, d)
            k, v = kv
        else:
            q, k, v = self.qkv(x).view(B, T, 3, self.heads, -1).permute(2, 0, 3, 1, 4).unbind(0)
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=p)  # (B, h, T, d)
        return self.proj(y.transpose(1, 2).reshape(B, T, D))  # (B, T, D)


class MLP(nn.Module):
    """Linear -> SiLU -> Linear. (GR00T uses GELU-tanh; on this CPU build F.gelu costs 3x F.silu.)"""

    def __init__(self, width: int, hidden: int):
        super().__init__()
        self.fc = nn.Linear(width, hidden)
        self.out = nn.Linear(hidden, width)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(F.silu(self.fc(x)))


class Block(nn.Module):
    """adaLN-Zero transformer block: attention (cross or self) then MLP."""

    def __init__(self, cfg: "DiTConfig", cross: bool):
        super().__init__()
        self.attn = Attention(cfg.width, cfg.heads, cfg.obs_token_dim if cross else None, cfg.dropout)
        self.mlp = MLP(cfg.width, int(cfg.width * cfg.mlp_ratio))
        self.dropout = cfg.dropout

    def forward(self, x: Tensor, mod: Tensor, kv: Optional[tuple[Tensor, Tensor]] = None) -> Tensor:
        # x (B, T, D); mod (B, 6, 1, D) = shift1, 1+scale1, gate1, shift2, 1+scale2, gate2
        sh1, sc1, g1, sh2, sc2, g2 = mod.unbind(1)  # each (B, 1, D)
        y = self.attn(modulate(x, sh1, sc1), kv)  # (B, T, D)
        if self.training and self.dropout > 0:
            y = F.dropout(y, self.dropout)
        x = torch.addcmul(x, g1, y)  # x + gate * y
        y = self.mlp(modulate(x, sh2, sc2))  # (B, T, D)
        if self.training and self.dropout > 0:
            y = F.dropout(y, self.dropout)
        return torch.addcmul(x, g2, y)  # (B, T, D)


class NoisyValueEncoder(nn.Module):
    """GR00T's action encoder for one embodiment: W3 swish(W2 [W1 x ; sin(tau)]).

    W2 [W1 x ; e] = (W2_x W1) x + W2_e e, so W1 is folded into `inp` and the time half is
    computed once per sample rather than once per token: the same function class, fewer ops.
    """

    def __init__(self, in_dim: int, width: int):
        super().__init__()
        self.inp = nn.Linear(in_dim, width)
        self.tau = nn.Linear(width, width, bias=False)
        self.out = nn.Linear(width, width)

    def forward(self, x: Tensor, tau_feat: Tensor) -> Tensor:
        # x (B, T, in_dim); tau_feat (B, D) sinusoid of the bucketed time
        return self.out(F.silu(self.inp(x) + self.tau(tau_feat).unsqueeze(1)))  # (B, T, D)


class SPIHead(nn.Module):
    """LayerNorm -> Linear -> GELU -> Linear, read from one token of an intermediate block."""

    def __init__(self, width: int, out_dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, width), nn.GELU(), nn.Linear(width, out_dim))

    def forward(self, h: Tensor) -> Tensor:
        return self.net(h)  # (B, out_dim)


# ----------------------------------------------------------------------------- config


@dataclass(frozen=True)
class DiTConfig:
    """Architecture and loss weights of the action head. Make variants with dataclasses.replace."""

    width: int = 128
    """Hidden size D of every query token."""
    depth: int = 4
    """Number of blocks (even = cross-attention, odd = self-attention)."""
    heads: int = 4
    """Attention heads; must divide width."""
    mlp_ratio: float = 4.0
    """MLP hidden size = mlp_ratio * width."""
    dropout: float = 0.0
    """Dropout on attention weights and residual branches (training only)."""
    action_dim: int = 7
    """pd_ee_delta_pose: delta position 3, delta rotation 3, gripper 1."""
    action_horizon: int = 16
    """H, the number of action queries / chunk length."""
    state_dim: int = 8
    """Size of the proprio state vector that becomes the s_t token (set from the dataset)."""
    obs_token_dim: int = 128
    """Feature size of the observation tokens the cross-attention reads."""
    num_future_tokens: int = 0
    """Learned tokens after s_t (GR00T N1.5 uses 32)."""
    spi_block: Optional[int] = None
    """1-based block whose output feeds the SPI heads; None -> round(0.75 * depth)."""
    use_progress: bool = True
    """Keep the progress query q_p and its head (False: ablation 'w/o progress')."""
    use_delta_state: bool = True
    """Keep the delta-state query q_ds and its head (False: ablation 'w/o ds'; both flags False
    is the plain flow-matching DiT, the paper's 'GR00T N1.5' row)."""
    spi_mode: Literal["regression", "flow"] = "regression"
    """'regression' (paper): MSE heads. 'flow' (reference code): p, ds flow-matched with the actions."""
    ds_dim: int = 7
    """Size of the delta-state target (position 3, rotation 3, gripper 1)."""
    lambda_prog: float = 0.1
    """Weight of the progress loss."""
    lambda_ds: float = 0.1
    """Weight of the delta-state loss."""
    num_inference_steps: int = 4
    """Euler steps per chunk at inference (dt = 1 / steps)."""
    time_freq_dim: int = 256
    """Size of the sinusoid that feeds the timestep MLP (GR00T: 256)."""

    def __post_init__(self):
        def bad(name: str, why: str):
            raise ValueError(f"DiTConfig.{name}={getattr(self, name)!r}: {why}")

        for name in ("width", "depth", "heads", "action_dim", "action_horizon", "state_dim", "obs_token_dim",
                     "ds_dim", "num_inference_steps", "time_freq_dim"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                bad(name, "must be a positive int")
        if self.width % self.heads:
            bad("width", f"must be divisible by heads={self.heads}")
        for name in ("width", "time_freq_dim"):  # sinusoidal embeddings of this size
            if getattr(self, name) % 2:
                bad(name, "must be even")
        if not self.mlp_ratio > 0:
            bad("mlp_ratio", "must be > 0")
        if not 0.0 <= self.dropout < 1.0:
            bad("dropout", "must be in [0, 1)")
        if not isinstance(self.num_future_tokens, int) or self.num_future_tokens < 0:
            bad("num_future_tokens", "must be an int >= 0")
        if self.spi_block is not None and not (isinstance(self.spi_block, int) and 1 <= self.spi_block <= self.depth):
            bad("spi_block", f"must be None or an int in [1, depth={self.depth}]")
        if self.spi_mode not in ("regression", "flow"):
            bad("spi_mode", "must be 'regression' or 'flow'")
        for name in ("lambda_prog", "lambda_ds"):
            if not getattr(self, name) >= 0:
                bad(name, "must be >= 0")

    @property
    def spi_block_index(self) -> int:
        """The 1-based block whose output the SPI heads read."""
        return self.spi_block if self.spi_block is not None else max(1, round(0.75 * self.depth))

    @classmethod
    def preset(cls, name: str, **overrides) -> "DiTConfig":
        """A named preset (see DIT_PRESETS), optionally with fields replaced."""
        if name not in DIT_PRESETS:
            raise KeyError(f"unknown DiT preset {name!r}; known: {sorted(DIT_PRESETS)}.{did_you_mean(name, DIT_PRESETS, n=1)}")
        return dataclasses.replace(DIT_PRESETS[name], **overrides)


DIT_PRESETS: dict[str, DiTConfig] = {
    # For unit tests: trains in seconds.
    "tiny": DiTConfig(width=32, depth=2, heads=2, mlp_ratio=2.0, obs_token_dim=16, time_freq_dim=32),
    # The CPU default: 128 x 4 trains at about 40 ms per batch-32 step on two threads
    # (reference.md section 4) and samples a chunk in about 5-6 ms on one thread.
    "cpu": DiTConfig(width=128, depth=4, heads=4, obs_token_dim=128),
    # GR00T N1.5's action head: 16 blocks of width 1536 (32 heads x 48), 32 future tokens.
    "paper": DiTConfig(width=1536, depth=16, heads=32, dropout=0.2, obs_token_dim=1536, num_future_tokens=32),
}


# ----------------------------------------------------------------------------- model


class DiT(nn.Module):
    """Flow-matching DiT action head with optional progress / delta-state (SPI) queries."""

    def __init__(self, cfg: DiTConfig):
        super().__init__()
        self.cfg = cfg
        D, H = cfg.width, cfg.action_horizon
        self.flow_spi = cfg.spi_mode == "flow"

        # Token layout: [s_t, future x F, (q_p), (q_ds), q_a x H]
        self.idx_p = 1 + cfg.num_future_tokens if cfg.use_progress else None
        self.idx_ds = 1 + cfg.num_future_tokens + int(cfg.use_progress) if cfg.use_delta_state else None
        self.n_prefix = 1 + cfg.num_future_tokens + int(cfg.use_progress) + int(cfg.use_delta_state)
        self.seq_len = self.n_prefix + H

        self.time_mlp = nn.Sequential(nn.Linear(cfg.time_freq_dim, D), nn.SiLU(), nn.Linear(D, D))
        self.state_enc = nn.Sequential(nn.Linear(cfg.state_dim, D), nn.SiLU(), nn.Linear(D, D))
        F_ = cfg.num_future_tokens
        self.future_tokens = nn.Parameter(0.02 * torch.randn(F_, D)) if F_ else None
        self.q_p = nn.Parameter(0.02 * torch.randn(1, D)) if cfg.use_progress else None
        self.q_ds = nn.Parameter(0.02 * torch.randn(1, D)) if cfg.use_delta_state else None
        self.action_enc = NoisyValueEncoder(cfg.action_dim, D)
        self.action_pos = nn.Parameter(0.02 * torch.randn(H, D))
        self.p_enc = NoisyValueEncoder(1, D) if self.flow_spi and cfg.use_progress else None
        self.ds_enc = NoisyValueEncoder(cfg.ds_dim, D) if self.flow_spi and cfg.use_delta_state else None

        self.blocks = nn.ModuleList(Block(cfg, cross=(i % 2 == 0)) for i in range(cfg.depth))
        # One linear makes every block's 6 modulation vectors plus the final layer's 2.
        self.adaln = nn.Linear(D, (6 * cfg.depth + 2) * D)
        scale_one = torch.zeros(6 * cfg.depth + 2, 1)
        scale_one[[6 * i + j for i in range(cfg.depth) for j in (1, 4)] + [6 * cfg.depth + 1]] = 1.0
        self.register_buffer("scale_one", scale_one.expand(-1, D).reshape(-1).clone(), persistent=False)
        self.action_out = nn.Linear(D, cfg.action_dim)
        self.progress_head = SPIHead(D, 1) if cfg.use_progress else None
        self.ds_head = SPIHead(D, cfg.ds_dim) if cfg.use_delta_state else None
        self._init_weights()

    def _init_weights(self):
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        for m in (self.adaln, self.action_out):  # adaLN-Zero: every block starts as identity
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # ---- pieces -----------------------------------------------------------------

    def conditioning(self, tau: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """tau (B,) -> block modulations (B, depth, 6, 1, D), final (B, 2, 1, D), encoder sinusoid (B, D)."""
        D, L = self.cfg.width, self.cfg.depth
        t = flow.discretize_tau(tau)  # (B,) int buckets
        temb = self.time_mlp(sinusoidal(t, self.cfg.time_freq_dim))  # (B, D)
        mod = self.adaln(F.silu(temb)) + self.scale_one  # (B, (6L + 2) D)
        return mod[:, : 6 * L * D].view(-1, L, 6, 1, D), mod[:, 6 * L * D :].view(-1, 2, 1, D), sinusoidal(t, D)

    def context_kv(self, obs_tokens: Tensor) -> list[Optional[tuple[Tensor, Tensor]]]:
        """Cross-attention keys/values per block (None for self-attention blocks)."""
        return [b.attn.context_kv(obs_tokens) if b.attn.cross else None for b in self.blocks]

    def embed_prefix(self, s_tok: Tensor, x_p: Optional[Tensor] = None, x_ds: Optional[Tensor] = None,
                     tau_feat: Optional[Tensor] = None) -> Tensor:
        """[s_t, future, q_p, q_ds] -> (B, n_prefix, D), s_tok = state_enc(state) (B, 1, D).

        In regression mode q_p / q_ds are bare learned queries; in flow mode they add the
        embedding of the noisy p / ds at this flow time.
        """
        B = s_tok.shape[0]
        toks = [s_tok]  # (B, 1, D)
        if self.future_tokens is not None:
            toks.append(self.future_tokens.expand(B, -1, -1))  # (B, F, D)
        for q, enc, val in ((self.q_p, self.p_enc, x_p), (self.q_ds, self.ds_enc, x_ds)):
            if q is not None:
                toks.append(q + enc(val.unsqueeze(1), tau_feat) if self.flow_spi else q.expand(B, 1, -1))  # (B, 1, D)
        return torch.cat(toks, dim=1)  # (B, n_prefix, D)

    def transform(self, prefix: Tensor, x_a: Tensor, block_mod: Tensor, final_mod: Tensor, tau_feat: Tensor,
                  kvs: list, need_spi: bool = True) -> dict[str, Optional[Tensor]]:
        """Run the blocks on [prefix, embedded noisy actions]; decode velocity and SPI heads."""
        H = self.cfg.action_horizon
        a = self.action_enc(x_a, tau_feat) + self.action_pos  # (B, H, D)
        x = torch.cat([prefix, a], dim=1)  # (B, T, D)
        h_spi, k_spi = None, self.cfg.spi_block_index
        for i, blk in enumerate(self.blocks):
            x = blk(x, block_mod[:, i], kvs[i])  # (B, T, D)
            if i + 1 == k_spi:
                h_spi = x
        v = self.action_out(modulate(x[:, -H:], final_mod[:, 0], final_mod[:, 1]))  # (B, H, A)
        p = self.progress_head(h_spi[:, self.idx_p]) if need_spi and self.progress_head is not None else None
        ds = self.ds_head(h_spi[:, self.idx_ds]) if need_spi and self.ds_head is not None else None
        return {"action": v, "progress": p, "delta_state": ds}

    def forward(self, obs_tokens: Tensor, state: Tensor, x_a: Tensor, tau: Tensor,
                x_p: Optional[Tensor] = None, x_ds: Optional[Tensor] = None) -> dict[str, Optional[Tensor]]:
        """One full evaluation at flow time tau (B,).

        Returns "action": velocity (B, H, A); "progress" (B, 1) / "delta_state" (B, ds_dim), or
        None when that head is disabled. In regression mode these are the SPI predictions, in
        flow mode their velocities (x_p (B, 1) and x_ds (B, ds_dim) are then the noisy inputs).
        """
        block_mod, final_mod, tau_feat = self.conditioning(tau)
        prefix = self.embed_prefix(self.state_enc(state).unsqueeze(1), x_p, x_ds, tau_feat)
        return self.transform(prefix, x_a, block_mod, final_mod, tau_feat, self.context_kv(obs_tokens))

    # ---- training -----------------------------------------------------------------

    def loss(self, batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """L = L_FM + lambda_prog L_prog + lambda_ds L_ds. Returns loss, fm, prog, ds (0 when off)."""
        cfg, action = self.cfg, batch[DIT_ACTION]
        B = action.shape[0]
        tau = batch[DIT_TAU] if DIT_TAU in batch else flow.sample_tau(B, device=action.device, dtype=action.dtype)
        noise = batch[DIT_NOISE] if DIT_NOISE in batch else torch.randn_like(action)
        x_p = x_ds = noise_p = noise_ds = None
        if self.flow_spi and cfg.use_progress:
            noise_p = torch.randn_like(batch[DIT_PROGRESS])
            x_p = flow.interpolate(noise_p, batch[DIT_PROGRESS], tau)
        if self.flow_spi and cfg.use_delta_state:
            noise_ds = torch.randn_like(batch[DIT_DELTA_STATE])
            x_ds = flow.interpolate(noise_ds, batch[DIT_DELTA_STATE], tau)
        out = self(batch[DIT_OBS_TOKENS], batch[DIT_STATE], flow.interpolate(noise, action, tau), tau, x_p, x_ds)

        fm = flow.masked_mse(out["action"], flow.target_velocity(noise, action), batch.get(DIT_ACTION_MASK))
        zero = fm.new_zeros(())
        spi_mask = batch.get(DIT_SPI_MASK)
        spi_mask = None if spi_mask is None else spi_mask.reshape(B, 1)
        prog = ds = zero
        if cfg.use_progress:
            target = flow.target_velocity(noise_p, batch[DIT_PROGRESS]) if self.flow_spi else batch[DIT_PROGRESS]
            prog = flow.masked_mse(out["progress"].unsqueeze(1), target.unsqueeze(1), spi_mask)
        if cfg.use_delta_state:
            ds_target = batch[DIT_DELTA_STATE]
            target = flow.target_velocity(noise_ds, ds_target) if self.flow_spi else ds_target
            ds = flow.masked_mse(out["delta_state"].unsqueeze(1), target.unsqueeze(1), spi_mask)
        return {"loss": fm + cfg.lambda_prog * prog + cfg.lambda_ds * ds, "fm": fm, "prog": prog, "ds": ds}

    # ---- inference ----------------------------------------------------------------

    def _initial_noise(self, B: int, ref: Tensor, noise, generator, scale: float = 1.0) -> dict[str, Tensor]:
        cfg = self.cfg
        given = dict(noise) if isinstance(noise, Mapping) else ({} if noise is None else {"action": noise})
        shapes = {"action": (B, cfg.action_horizon, cfg.action_dim)}
        if self.flow_spi:
            shapes.update({k: (B, d) for k, on, d in (("progress", cfg.use_progress, 1),
                                                      ("delta_state", cfg.use_delta_state, cfg.ds_dim)) if on})
        draw = lambda shp: scale * torch.randn(shp, generator=generator, device=ref.device, dtype=ref.dtype)  # noqa: E731
        return {k: given[k] if k in given else draw(shp) for k, shp in shapes.items()}

    @torch.no_grad()
    def sample(self, obs_tokens: Tensor, state: Tensor, noise: Tensor | Mapping[str, Tensor] | None = None,
               generator: Optional[torch.Generator] = None, num_steps: Optional[int] = None,
               cache: bool = True, noise_scale: float = 1.0) -> dict[str, Optional[Tensor]]:
        """Integrate one action chunk with Euler steps from noise.

        obs_tokens (B, N, obs_token_dim), state (B, state_dim). `noise` fixes the starting point:
        a (B, H, A) tensor for the actions, or a dict with "action" (and, in flow mode,
        "progress" (B, 1) / "delta_state" (B, ds_dim)); whatever is missing is drawn from
        `generator`. Returns "actions" (B, H, A), "progress" (B, 1), "delta_state" (B, ds_dim),
        the SPI entries being None when their head is disabled. Regression-mode SPI values are
        the heads' outputs at the last Euler step (the least noisy action tokens).

        noise_scale multiplies the drawn starting noise (a sampling temperature: 1 is the training
        distribution's N(0, I), 0 a deterministic chunk per observation); given noise is used as is.

        cache=True computes the observation keys/values, the time conditioning of all steps
        and (regression mode) the prefix tokens once; cache=False recomputes every step.
        """
        n, B = num_steps or self.cfg.num_inference_steps, state.shape[0]
        x0 = self._initial_noise(B, state, noise, generator, noise_scale)
        last: dict[str, Optional[Tensor]] = {}  # the outputs of the last step (regression-mode SPI)
        if cache:
            kvs = self.context_kv(obs_tokens)  # once per chunk
            taus = torch.arange(n, device=state.device, dtype=state.dtype).div(n).repeat_interleave(B)  # (n B,)
            block_mod, final_mod, tau_feat = (c.view(n, B, *c.shape[1:]) for c in self.conditioning(taus))
            s_tok = self.state_enc(state).unsqueeze(1)  # (B, 1, D)
            prefix = None if self.flow_spi else self.embed_prefix(s_tok)  # no tau in regression mode

        def velocity(x: Mapping[str, Tensor], i: int, tau: float) -> dict[str, Optional[Tensor]]:
            x_p, x_ds = x.get("progress"), x.get("delta_state")
            if cache:
                pre = prefix if prefix is not None else self.embed_prefix(s_tok, x_p, x_ds, tau_feat[i])
                out = self.transform(pre, x["action"], block_mod[i], final_mod[i], tau_feat[i], kvs,
                                     need_spi=self.flow_spi or i == n - 1)
            else:
                out = self(obs_tokens, state, x["action"], state.new_full((B,), tau), x_p, x_ds)
            if i == n - 1:
                last.update(out)
            return out

        x = flow.euler_integrate(velocity, x0, n)
        spi = x if self.flow_spi else last
        return {"actions": x["action"], "progress": spi.get("progress"), "delta_state": spi.get("delta_state")}

    # ---- cost ---------------------------------------------------------------------

    def flops_per_chunk(self, num_obs_tokens: int, num_steps: Optional[int] = None) -> int:
        """Matmul FLOPs (2 x multiply-adds) of one cached `sample` call with batch 1.

        Counts linear layers and attention score/value products; ignores norms, activations
        and adds (a lower bound on the work, the yardstick for the latency benchmark).
        """
        c, n = self.cfg, num_steps or self.cfg.num_inference_steps
        D, H, N, T = c.width, c.action_horizon, num_obs_tokens, self.seq_len
        hid = int(D * c.mlp_ratio)
        n_cross = (c.depth + 1) // 2
        lin = lambda rows, i, o: 2 * rows * i * o  # noqa: E731
        once = n_cross * lin(N, c.obs_token_dim, 2 * D)  # cached keys/values
        once += lin(n, c.time_freq_dim, D) + lin(n, D, D) + lin(n, D, (6 * c.depth + 2) * D)  # time conditioning
        spi_head = lambda o: lin(1, D, D) + lin(1, D, o)  # noqa: E731
        heads = (spi_head(1) if c.use_progress else 0) + (spi_head(c.ds_dim) if c.use_delta_state else 0)
        enc = lambda rows, i: lin(rows, i, D) + lin(1, D, D) + lin(rows, D, D)  # noqa: E731
        step = enc(H, c.action_dim)
        once += lin(1, c.state_dim, D) + lin(1, D, D)  # state token
        if self.flow_spi:  # noisy p / ds embedded and their velocities decoded every step
            step += (enc(1, 1) if c.use_progress else 0) + (enc(1, c.ds_dim) if c.use_delta_state else 0) + heads
        else:  # heads read once, at the last step
            once += heads
        for i in range(c.depth):
            if i % 2 == 0:  # cross: q, out projection, scores and values against N keys
                step += lin(T, D, D) * 2 + 2 * 2 * T * N * D
            else:  # self: qkv, out projection, T x T scores and values
                step += lin(T, D, 3 * D) + lin(T, D, D) + 2 * 2 * T * T * D
            step += lin(T, D, hid) + lin(T, hid, D)
        step += lin(H, D, c.action_dim)
        return int(once + n * step)
