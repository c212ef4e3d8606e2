"""Task definitions: stages, success predicates and the setup each subtask starts from."""
from tdhd_rl.envs.tasks.needle import NEEDLE_TASKS, TaskSpec
from tdhd_rl.envs.tasks.tissue import TISSUE_TASKS

TASKS = {**NEEDLE_TASKS, **TISSUE_TASKS}
#: the suites and their stages, in order
SUITES = {"needle": NEEDLE_TASKS["needle"].stages, "tissue": TISSUE_TASKS["tissue"].stages}

__all__ = ["SUITES", "TASKS", "TaskSpec", "resolve_tasks"]


def resolve_tasks(suite: str, tasks=None) -> list[str]:
    """``tasks`` checked against ``TASKS``, or (None) the suite's subtasks in stage order."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; choose one of {sorted(SUITES)}.")
    if tasks is None:
        return [f"{suite}_{stage}" for stage in SUITES[suite]]
    tasks = list(tasks)
    for task in tasks:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; choose from {sorted(TASKS)}.")
    return tasks
