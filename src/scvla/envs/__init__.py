from scvla.envs.factory import EnvConfig, ScvlaEnv, make_env, make_maniskill_env
from scvla.envs.tasks import PAPER_TASK_SPECS, TaskSpec, get_task, resolve_tasks, supported_tasks

__all__ = [
    "EnvConfig", "ScvlaEnv", "make_env", "make_maniskill_env",
    "PAPER_TASK_SPECS", "TaskSpec", "get_task", "resolve_tasks", "supported_tasks",
]
