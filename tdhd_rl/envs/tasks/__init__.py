"""The task suites, one object each (:class:`~tdhd_rl.envs.tasks.suite.Suite`), and the task
envs they define.

:data:`SUITES` is the one registry: the suites in order (their index is the privileged
``suite_id``), each holding its stages, instructions, task envs, scene, placement, success
predicates, privileged extras, disturbances and expert. :data:`TASKS` and :func:`resolve_tasks`
derive from it. A new suite is one file, ``tasks/<suite>.py``, defining its :class:`Suite`
object, plus its entry here.

>>> from tdhd_rl.envs.tasks import SUITES, TASKS, resolve_tasks
>>> list(SUITES), resolve_tasks("tissue")
(['needle', 'tissue'], ['tissue_reach', 'tissue_lift', 'tissue_resection'])
>>> TASKS["needle_regrasp"].setup_stages
('reach', 'pick')
"""
from tdhd_rl.envs.tasks.needle import NEEDLE
from tdhd_rl.envs.tasks.spec import TaskSpec
from tdhd_rl.envs.tasks.suite import Suite
from tdhd_rl.envs.tasks.tissue import TISSUE

__all__ = ["SUITES", "Suite", "TASKS", "TaskSpec", "instructions", "resolve_tasks", "suite_id"]

#: every suite, by name, in ``suite_id`` order (needle 0, tissue 1)
SUITES: dict[str, Suite] = {suite.name: suite for suite in (NEEDLE, TISSUE)}
#: every task env of every suite, by name
TASKS: dict[str, TaskSpec] = {name: task for suite in SUITES.values() for name, task in suite.tasks.items()}


def suite_id(name: str) -> int:
    """The index of suite ``name`` in :data:`SUITES` (the privileged ``suite_id``)."""
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; choose one of {sorted(SUITES)}.")
    return list(SUITES).index(name)


def instructions(suites=None) -> list[str]:
    """The instruction of every stage of ``suites`` (names; default: all), in suite and stage
    order: what a tokenizer for a policy of these suites must know.

    >>> from tdhd_rl.language import InstructionTokenizer
    >>> InstructionTokenizer(instructions(["needle"])).encode("hand the needle over to the right instrument")[:3]
    array([ 4, 14, 11])
    """
    names = list(SUITES) if suites is None else list(suites)
    for name in names:
        if name not in SUITES:
            raise ValueError(f"unknown suite {name!r}; choose one of {sorted(SUITES)}.")
    return [text for name in names for text in SUITES[name].instructions.values()]


def resolve_tasks(suite: str, tasks=None) -> list[str]:
    """``tasks`` checked against ``TASKS``, or (None) the suite's subtasks in stage order."""
    if suite not in SUITES:
        raise ValueError(f"unknown suite {suite!r}; choose one of {sorted(SUITES)}.")
    if tasks is None:
        return [SUITES[suite].subtask(stage).name for stage in SUITES[suite].stages]
    tasks = list(tasks)
    for task in tasks:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; choose from {sorted(TASKS)}.")
    return tasks
