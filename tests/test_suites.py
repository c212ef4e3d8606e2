"""Suites as objects: one registry, one object per suite file, no suite-name branching
elsewhere, and the policy package importing no simulator."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tdhd_rl.envs.tasks import SUITES, TASKS, Suite, TaskSpec, instructions, resolve_tasks, suite_id
from tdhd_rl.envs.tasks.needle import NEEDLE
from tdhd_rl.envs.tasks.tissue import TISSUE

PACKAGE = Path(__file__).resolve().parents[1] / "tdhd_rl"


def test_one_registry_in_suite_id_order():
    assert SUITES == {"needle": NEEDLE, "tissue": TISSUE}
    assert [suite_id(n) for n in SUITES] == [0, 1]  # the privileged suite_id the recordings hold
    assert list(TASKS) == [*NEEDLE.tasks, *TISSUE.tasks]
    assert NEEDLE.stages == ("reach", "pick", "regrasp") and TISSUE.stages == ("reach", "lift", "resection")
    assert resolve_tasks("needle") == ["needle_reach", "needle_pick", "needle_regrasp"]
    assert len(instructions()) == 6 and instructions(["tissue"])[0] == TISSUE.instructions["reach"]
    with pytest.raises(ValueError, match="'suture'"):
        suite_id("suture")


def test_every_task_names_its_suites_stages():
    for suite in SUITES.values():
        for task in suite.tasks.values():
            assert task.suite == suite.name and set(task.stages + task.setup_stages) <= set(suite.stages)
        for stage in suite.stages:
            assert suite.subtask(stage).stages == (stage,)
            assert suite.subtask(stage).setup_stages == suite.stages[: suite.stages.index(stage)]


@pytest.mark.parametrize("kwargs, match", [
    (dict(name="3d", instructions={"a": "x"}, tasks=(), style=("a", "b", "c")), "'3d'"),
    (dict(name="s", instructions={"a": ""}, tasks=(), style=("a", "b", "c")), "non-empty instruction"),
    (dict(name="s", instructions={"a": "x"}, tasks=(TaskSpec("s_a", "t", ("a",)),), style=("a", "b", "c")), "'t'"),
    (dict(name="s", instructions={"a": "x"}, tasks=(TaskSpec("s_a", "s", ("b",)),), style=("a", "b", "c")), r"\['b'\]"),
    (dict(name="s", instructions={"a": "x"}, tasks=(), style=("a", "b", "c")), "s_a"),
    (dict(name="s", instructions={"a": "x"}, tasks=(TaskSpec("s_a", "s", ("a",)),), style=("a",)), "style"),
])
def test_suite_checks_its_facts(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Suite(**kwargs)


def test_no_suite_name_branching_outside_the_suites_files():
    """A comparison with, or a lookup by, a suite's name literal is the suite's own business
    (docstring examples aside)."""
    own = {PACKAGE / "envs" / "tasks" / f"{name}.py" for name in SUITES}
    names = "|".join(SUITES)
    branch = re.compile(rf'[=!]=\s*"({names})"|"({names})"\s*[=!]=|\[\s*"({names})"\s*\]|if .* in \(\s*"({names})"')
    found = [f"{path.relative_to(PACKAGE)}:{i}: {line.strip()}"
             for path in PACKAGE.rglob("*.py") if path not in own
             for i, line in enumerate(path.read_text().splitlines(), 1)
             if branch.search(line) and not line.strip().startswith(">>>")]
    assert not found, "\n".join(found)


def test_the_policy_package_imports_no_simulator():
    code = ("import sys, tdhd_rl.modules; "
            "print(sorted(m for m in sys.modules if m == 'pybullet' or m.startswith('tdhd_rl.envs')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_envs_import_pybullet_only_to_build_a_scene():
    code = "import sys, tdhd_rl.envs, tdhd_rl.envs.tasks.spec; print('pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
