"""What travels over the socket, in one place: message keys, the observation a client must send, the checks.

Conversation (openpi's): on connect the server sends one metadata frame; then every frame the client sends
is an observation dict and gets exactly one reply dict:
    {"actions": (chunk, 7) array, "p_hat": float, "ds_hat": 7 floats, "server_timing": {...}}   or   {"error": "..."}
p_hat (predicted task progress, 0..1) and ds_hat (predicted TCP motion over the next ds_horizon steps:
position m, rotation rad, gripper) are plain numbers, so openpi's ActionChunkBroker (which slices every
array along the chunk axis) passes them through; they are absent for an SPI ablation without that head.
A residual policy also says "planned" (whether a new base chunk was drawn for this step).

Control messages (ours, optional; the plain openpi client never needs them): a frame {"control": "reset"}
clears this connection's per-episode state (the residual's base chunk queue); {"control": "reseed",
"seed": s} fixes the flow-noise stream the way the evaluation harness does per episode seed, so a remote
evaluation equals an in-process one. Both are answered {"ok": True}.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PROTOCOL = "scvla-serve/1"  # in the metadata frame, for clients that want to check

# reply keys
ACTIONS, P_HAT, DS_HAT, PLANNED, SERVER_TIMING, ERROR, OK = (
    "actions", "p_hat", "ds_hat", "planned", "server_timing", "error", "ok")
# control messages
CONTROL, SEED = "control", "seed"
RESET, RESEED = "reset", "reseed"


class ProtocolError(ValueError):
    """A message the server cannot act on; its text goes back to the client as {"error": ...}."""


@dataclass(frozen=True)
class ObsField:
    """One observation entry a client must send every step."""

    key: str
    shape: tuple[int, ...]
    dtype: str
    unit: str

    def spec(self) -> dict:
        return {"shape": list(self.shape), "dtype": self.dtype, "unit": self.unit}


def observation_fields(obs_mode: str, state_dim: int, num_views: int = 2, camera_size: int = 128) -> list[ObsField]:
    """The entries of `ScvlaEnv`'s observation that the policy reads (`qpos` is not read, so not required)."""
    fields = [
        ObsField("state", (state_dim,), "float32",
                 "the task's ManiSkill state vector (SI units: m, rad, m/s), as ScvlaEnv returns it"),
        ObsField("tcp_pose", (7,), "float32", "TCP position in the world frame (m) + orientation quaternion wxyz"),
        ObsField("gripper", (1,), "float32", "gripper opening: the last finger joint position (m, 0 .. 0.04)"),
    ]
    if obs_mode == "rgb":
        fields.append(ObsField("rgb", (num_views, camera_size, camera_size, 3), "uint8",
                               "camera views (base camera, hand camera), RGB 0..255"))
    return fields


def check_observation(msg: object, fields: list[ObsField]) -> dict[str, np.ndarray]:
    """The observation the policy reads, or a `ProtocolError` naming the first problem. Extra keys are ignored."""
    if not isinstance(msg, dict):
        raise ProtocolError(f"expected an observation dict (msgpack map), got {type(msg).__name__}")
    missing = [f.key for f in fields if f.key not in msg]
    if missing:
        raise ProtocolError(f"observation is missing {missing}; send {[f.key for f in fields]} "
                            "(see the metadata frame's 'observation')")
    obs = {}
    for f in fields:
        v = msg[f.key]
        if not isinstance(v, np.ndarray):
            raise ProtocolError(f"observation[{f.key!r}] must be a numpy array (msgpack_numpy), "
                                f"got {type(v).__name__}")
        if v.dtype != np.dtype(f.dtype):
            raise ProtocolError(f"observation[{f.key!r}] has dtype {v.dtype}, expected {f.dtype}")
        if v.shape != f.shape:
            raise ProtocolError(f"observation[{f.key!r}] has shape {list(v.shape)}, expected {list(f.shape)}")
        if v.dtype.kind == "f" and not np.isfinite(v).all():
            raise ProtocolError(f"observation[{f.key!r}] contains NaN or inf")
        obs[f.key] = v
    return obs


def check_control(msg: dict) -> tuple[str, int | None]:
    """(command, seed) of a control message."""
    cmd = msg[CONTROL]
    if cmd == RESET:
        return RESET, None
    if cmd == RESEED:
        seed = msg.get(SEED)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= int(seed) < 2**63:
            raise ProtocolError(f"control 'reseed' needs an integer 'seed' in [0, 2**63), got {seed!r}")
        return RESEED, int(seed)
    raise ProtocolError(f"unknown control {cmd!r}: use {RESET!r} or {RESEED!r}")
