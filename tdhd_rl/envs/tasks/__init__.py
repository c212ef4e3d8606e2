"""Task definitions: stages, success predicates and the setup each subtask starts from."""
from tdhd_rl.envs.tasks.needle import NEEDLE_TASKS, TaskSpec

TASKS = {**NEEDLE_TASKS}

__all__ = ["TASKS", "TaskSpec"]
