"""What users run does not change under a refactoring: the scripted expert's rollout of every
task (fixed seeds, with and without the evaluation disturbances) is bit-identical to the one
recorded in ``tests/golden/expert_rollouts.npz`` (see :mod:`tdhd_rl.testing.golden` for what
is recorded, why it runs in its own process, and how a change meant to alter the simulation
re-records it)."""
import subprocess
import sys
from pathlib import Path

import pytest

from tdhd_rl.testing.golden import CASES, NOT_COMPARABLE, compare, expert_trajectory, machine

GOLDEN = Path(__file__).parent / "golden" / "expert_rollouts.npz"
#: one rollout per suite, plus a subtask whose reset runs two setup stages: the default suite
FAST = ("needle", "tissue", "needle_regrasp")


def _check(names):
    proc = subprocess.run([sys.executable, "-m", "tdhd_rl.testing.golden", "check", str(GOLDEN), "--cases", *names],
                          capture_output=True, text=True)
    if proc.returncode == NOT_COMPARABLE:  # recorded on another CPU: bit-identity does not carry over
        pytest.skip(proc.stdout.strip().splitlines()[-1])
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"{len(names)} case(s): bit-identical" in proc.stdout


def test_expert_rollouts_are_bit_identical():
    _check(FAST)


@pytest.mark.slow
def test_expert_rollouts_are_bit_identical_all_tasks():
    _check([c[0] for c in CASES if c[0] not in FAST])


def test_compare_names_what_differs():
    """The comparison catches a different rollout (another seed) and says where."""
    seed0 = expert_trajectory("needle_reach", None, 0)
    assert compare(seed0, dict(seed0), "needle_reach") == []
    problems = compare(expert_trajectory("needle_reach", None, 1), seed0, "needle_reach")
    assert any("needle_reach/action" in p for p in problems)
    assert any("frames_sha256" in p for p in problems)
    assert compare({}, seed0, "x")[0] == "x/action: only in the recording"


def test_a_recording_of_another_cpu_is_not_compared(tmp_path):
    """A recording names the CPU it was made on; checked on another, nothing is compared (exit
    NOT_COMPARABLE, which the tests above turn into a skip), on the same one it is."""
    import numpy as np

    path = tmp_path / "golden.npz"
    np.savez(path, machine=np.array("Other vendor family 0 model 0 elsewhere (no avx512)"), **{"needle_reach/action": np.zeros(1)})
    args = [sys.executable, "-m", "tdhd_rl.testing.golden", "check", str(path), "--cases", "needle_reach"]
    proc = subprocess.run(args, capture_output=True, text=True)
    assert proc.returncode == NOT_COMPARABLE and "nothing was compared" in proc.stdout
    np.savez(path, machine=np.array(machine()), **{"needle_reach/action": np.zeros(1)})
    proc = subprocess.run(args, capture_output=True, text=True)
    assert proc.returncode == 1 and "needle_reach/action: shape" in proc.stdout
