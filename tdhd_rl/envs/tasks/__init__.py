"""Task definitions: stages, success predicates and the setup each subtask starts from."""
from tdhd_rl.envs.tasks.needle import NEEDLE_TASKS, TaskSpec
from tdhd_rl.envs.tasks.tissue import TISSUE_TASKS

TASKS = {**NEEDLE_TASKS, **TISSUE_TASKS}

__all__ = ["TASKS", "TaskSpec"]
