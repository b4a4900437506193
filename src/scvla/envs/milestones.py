"""Task milestones: how far an episode got, so an evaluation says where its failures stop.

A success rate says how often a policy finishes; the milestones say where the other episodes stopped (a StackCube
policy that grasps the red cube in 90% of its episodes but stacks it in 30% is limited by placing, not by reaching).
Each milestone is a probe of the simulator's state, read after every step; an episode's record keeps, per
milestone, whether it was ever reached, and whether it still holds at the episode's last step (a StackCube failure
that placed the cube and still holds it at the step limit did not let go; one that no longer has it on the green
cube knocked it off). The paper's four tasks have two ordered milestones each, read from
ManiSkill's own evaluation where it exposes them; another task gets the boolean `is_*` flags its `evaluate()`
returns, less the `*static*` ones (a robot at rest is no progress), or none.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from scvla.envs.factory import _np  # ManiSkill's torch (or numpy) values as numpy

Probe = Callable[[Any, dict], bool]  # (the unwrapped ManiSkill env, the step's info dict) -> reached now

LINED_UP_DEPTH_M = 0.05  # PegInsertionSide: "lined up" = on the hole's axis, at most this far short of success depth
UPRIGHT_TOL_RAD = 0.08  # LiftPegUpright's own tolerance on the peg's angle (its evaluate())
# A grasp probe is a contact query (~1.2 ms, an eighth of a simulator step here): probing every 4th step (and the
# last) keeps evaluation within a few percent of its cost without probes; a grasp or a placement lasts far longer.
PROBE_EVERY = 4


@dataclass(frozen=True)
class Milestone:
    name: str
    meaning: str
    probe: Probe


def _first(x: Any) -> Any:
    return _np(x).reshape(-1)[0]


def _flag(key: str) -> Probe:
    return lambda env, info: bool(info.get(key, False))


def _grasping(actor: str) -> Probe:
    return lambda env, info: bool(_first(env.agent.is_grasping(getattr(env, actor))))


def _peg_upright(env: Any, info: dict) -> bool:
    """The orientation half of LiftPegUpright's success (the other half: resting on the table): the third "XYZ"
    Euler angle of the peg's pose within 0.08 rad of +-pi/2, from its quaternion (numpy: a tenth of torch's cost
    on one pose)."""
    q = env.peg.pose.q
    w, x, y, z = _np(q).reshape(-1, 4)[0]
    yaw = math.atan2(-2 * (x * y - w * z), 1 - 2 * (y * y + z * z))
    return abs(abs(yaw) - math.pi / 2) < UPRIGHT_TOL_RAD


def _peg_lined_up(env: Any, info: dict) -> bool:
    """PegInsertionSide: the peg's head on the hole's axis (within its radius) and near the success depth."""
    if "peg_head_pos_at_hole" not in info:
        return False
    head = np.asarray(info["peg_head_pos_at_hole"], dtype=np.float64).reshape(-1)
    radius = float(_first(env.box_hole_radii))
    return bool(abs(head[1]) <= radius and abs(head[2]) <= radius and head[0] >= -0.015 - LINED_UP_DEPTH_M)


PAPER_MILESTONES: dict[str, tuple[Milestone, ...]] = {
    "StackCube-v1": (
        Milestone("grasped", "the red cube is grasped", _flag("is_cubeA_grasped")),
        Milestone("on_cube_b", "the red cube rests on the green one", _flag("is_cubeA_on_cubeB")),
    ),
    "PlaceSphere-v1": (
        Milestone("grasped", "the sphere is grasped", _flag("is_obj_grasped")),
        Milestone("on_bin", "the sphere is on the target", _flag("is_obj_on_bin")),
    ),
    "LiftPegUpright-v1": (
        Milestone("grasped", "the peg is grasped", _grasping("peg")),
        Milestone("upright", "the peg stands upright (anywhere)", _peg_upright),
    ),
    "PegInsertionSide-v1": (
        Milestone("grasped", "the peg is grasped", _grasping("peg")),
        Milestone("lined_up", f"the peg's head is on the hole's axis, within {LINED_UP_DEPTH_M * 100:.0f} cm of "
                              "the success depth", _peg_lined_up),
    ),
}


def milestones_for(task: str, info: dict) -> tuple[Milestone, ...]:
    """The task's milestones; for a task outside the paper's four, its `is_*` flags (from a reset's `info`)."""
    if task in PAPER_MILESTONES:
        return PAPER_MILESTONES[task]
    return tuple(Milestone(k[3:], f"ManiSkill's {k}", _flag(k)) for k, v in info.items()
                 if k.startswith("is_") and "static" not in k and isinstance(v, (bool, np.bool_)))


class MilestoneTracker:
    """Whether each milestone was reached at any step of the current episode (`reached`), and which hold at the
    last step it was told of as the episode's last (`at_end`)."""

    def __init__(self, env: Any, task: str, info: dict, every: int = PROBE_EVERY):
        """`info`: the episode's reset info (ManiSkill evaluates the initial state, too)."""
        self._env, self._every, self._steps = env.unwrapped, every, 0
        self.milestones = milestones_for(task, info)
        self.reached = {m.name: False for m in self.milestones}
        self.at_end = {m.name: False for m in self.milestones}
        self.update(info, last=True)

    def update(self, info: dict, last: bool = False) -> None:
        """After a step; probes every `every`-th step, and always when `last` (the episode's final step: then
        every milestone, reached before or not, so `at_end` is the final state's)."""
        self._steps += 1
        if not (last or self._steps % self._every == 0):
            return
        for m in self.milestones:
            if last:
                self.at_end[m.name] = bool(m.probe(self._env, info))
                self.reached[m.name] = self.reached[m.name] or self.at_end[m.name]
            elif not self.reached[m.name] and m.probe(self._env, info):
                self.reached[m.name] = True
