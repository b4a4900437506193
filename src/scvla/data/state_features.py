"""What the policy sees of the state vector: ManiSkill's flat state as it is, or object-centred features.

    raw       ManiSkill's `state` observation unchanged (the paper's recipe): joint positions and velocities,
              the TCP pose, and every object pose in the world frame.
    relative  what a grasp-and-place decision depends on, with nothing an episode can be looked up by:
              the arm's joint angles and all joint velocities are dropped (the finger openings stay), every
              object position becomes its offset from the TCP, and each pair of objects gets its offset too;
              orientations, sizes and flags stay as they are.
    relative_joints  `relative`, keeping the arm's joint angles (velocities still dropped): where the arm's
              configuration matters (reorienting a peg near joint limits) and is not an episode's fingerprint.

Why: a state policy trained on 100 motion-planned paths memorises them (StackCube: 0.79 from its own demos'
initial states, 0.22 from new ones). With absolute poses and velocities every frame of every demo is unique,
so the net can key the chunk on the episode; with offsets, two demos that approach a cube from the same side
look alike, which is what should transfer.

The layouts below are ManiSkill 3.0.1's `flatten_state_dict(agent, extra)` order for the Panda, `state` mode;
`tests/test_state_features.py` checks them against the live environments.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from scvla.errors import ScvlaError

StateFeatures = Literal["raw", "relative", "relative_joints"]
STATE_FEATURES = ("raw", "relative", "relative_joints")

# (key, width) in flattened order. Object keys end in `_pose` (position 3 + quaternion 4) or `_pos` (position 3).
_AGENT = (("agent/qpos", 9), ("agent/qvel", 9))
LAYOUTS: dict[str, tuple[tuple[str, int], ...]] = {
    "StackCube-v1": _AGENT + (("extra/tcp_pose", 7), ("extra/cubeA_pose", 7), ("extra/cubeB_pose", 7),
                              ("extra/tcp_to_cubeA_pos", 3), ("extra/tcp_to_cubeB_pos", 3),
                              ("extra/cubeA_to_cubeB_pos", 3)),
    "PlaceSphere-v1": _AGENT + (("extra/is_grasped", 1), ("extra/tcp_pose", 7), ("extra/bin_pos", 3),
                                ("extra/obj_pose", 7), ("extra/tcp_to_obj_pos", 3)),
    "LiftPegUpright-v1": _AGENT + (("extra/tcp_pose", 7), ("extra/obj_pose", 7)),
    "PegInsertionSide-v1": _AGENT + (("extra/tcp_pose", 7), ("extra/peg_pose", 7), ("extra/peg_half_size", 3),
                                     ("extra/box_hole_pose", 7), ("extra/box_hole_radius", 1)),
}
_ARM_JOINTS = 7  # qpos[:7] is the arm, qpos[7:9] the two fingers


def _slices(task: str, features: str = "relative") -> dict[str, slice]:
    if task not in LAYOUTS:
        raise ScvlaError(f"--data.state-features {features} has no state layout for {task!r}: "
                         f"it knows {sorted(LAYOUTS)}; use --data.state-features raw")
    out, i = {}, 0
    for key, width in LAYOUTS[task]:
        out[key] = slice(i, i + width)
        i += width
    return out


def raw_width(task: str) -> int:
    return sum(w for _, w in LAYOUTS[task])


def _is_object_position(key: str) -> bool:
    """An absolute object position: `*_pose` / `*_pos` that is neither the TCP's nor already an offset."""
    name = key.split("/")[-1]
    return (name.endswith("_pose") or name.endswith("_pos")) and name != "tcp_pose" and "_to_" not in name


def transform(task: str, features: StateFeatures, state: np.ndarray) -> np.ndarray:
    """(..., D_raw) ManiSkill state -> (..., D) the policy's state input, in env units."""
    if features == "raw":
        return state
    if features not in STATE_FEATURES:
        raise ScvlaError(f"--data.state-features {features!r}: use one of {', '.join(STATE_FEATURES)}")
    sl = _slices(task, features)
    if state.shape[-1] != raw_width(task):
        raise ScvlaError(f"a {task} state vector has {raw_width(task)} values in ManiSkill 3.0.1, got "
                         f"{state.shape[-1]}: the demos or the env come from another ManiSkill version")
    tcp = state[..., sl["extra/tcp_pose"]][..., :3]
    joints = 0 if features == "relative_joints" else _ARM_JOINTS  # keep the arm's angles, or the fingers only
    parts = [state[..., sl["agent/qpos"]][..., joints:], state[..., sl["extra/tcp_pose"]][..., 3:]]
    objects = []
    for key, _ in LAYOUTS[task]:
        if key.startswith("agent/") or key == "extra/tcp_pose":
            continue
        v = state[..., sl[key]]
        if _is_object_position(key):
            objects.append(v[..., :3])
            parts.append(v[..., :3] - tcp)
            parts.append(v[..., 3:])  # the quaternion of a pose (empty for a position)
        else:
            parts.append(v)  # offsets ManiSkill already gives, sizes, flags
    for i in range(len(objects)):
        for j in range(i + 1, len(objects)):
            parts.append(objects[j] - objects[i])
    return np.concatenate(parts, -1).astype(np.float32)
