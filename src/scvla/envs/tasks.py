"""The task registry: which ManiSkill tasks we support and their paper settings.

A task is supported when ManiSkill ships a Panda motion-planning solution for it (that is
how demonstrations are made). The paper's four tasks carry its episode limits and
instructions; any other task with a solution works with generic defaults.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

from scvla.checks import did_you_mean
from scvla.errors import ScvlaError


@dataclass(frozen=True)
class TaskSpec:
    name: str
    max_episode_steps: int
    instruction: str
    # Steps to hold the last pose (gripper open) after the plan, until success holds;
    # PlaceSphere's planner ends with the sphere still rolling (reference.md section 4).
    settle_steps: int = 20
    # The gripper command the task's motion planner closes with (open is always +1). LiftPegUpright's solution
    # closes to -0.6 (`close_gripper(gripper_state=-0.6)`), loose enough for the peg to pivot upright in the hand;
    # a snapped gripper (`--gripper binary | latch`) executes this value, as the demonstrations did.
    gripper_closed: float = -1.0

    @property
    def gripper_threshold(self) -> float:
        """A command below this closes: the midpoint of the planner's open (+1) and closed commands."""
        return (1.0 + self.gripper_closed) / 2


PAPER_TASK_SPECS: dict[str, TaskSpec] = {
    t.name: t
    for t in [
        TaskSpec("StackCube-v1", 800, "stack the red cube on top of the green cube"),
        TaskSpec("PlaceSphere-v1", 500, "pick up the ball and place it in the target position"),
        TaskSpec("LiftPegUpright-v1", 800, "pick up the peg and place it upright", gripper_closed=-0.6),
        TaskSpec("PegInsertionSide-v1", 800, "pick up the peg and insert it into the hole in the box"),
    ]
}
DEFAULT_MAX_EPISODE_STEPS = 800


@cache
def motion_planning_solutions() -> dict:
    """ManiSkill's Panda motion-planning solutions, by task name (imported lazily: it is slow)."""
    from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS

    return dict(MP_SOLUTIONS)


def supported_tasks() -> list[str]:
    return sorted(motion_planning_solutions())


def get_task(name: str) -> TaskSpec:
    """The spec of `name`; an unknown name fails at once with the supported list."""
    if name in PAPER_TASK_SPECS:
        return PAPER_TASK_SPECS[name]
    tasks = supported_tasks()
    if name not in tasks:
        raise ScvlaError(f"unknown task {name!r}.{did_you_mean(name, tasks, n=1)} Supported tasks: {', '.join(tasks)}")
    words = name.split("-")[0]
    return TaskSpec(name, DEFAULT_MAX_EPISODE_STEPS, f"solve the task {words}")


def resolve_tasks(spec: str) -> list[str]:
    """'all' -> the paper's four tasks; 'A,B' -> both (each checked)."""
    names = list(PAPER_TASK_SPECS) if spec == "all" else [s.strip() for s in spec.split(",") if s.strip()]
    for n in names:
        get_task(n)
    return names
