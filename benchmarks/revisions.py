"""Measure the same thing under two code revisions, interleaved, in one run.

The benchmarks that compare "before" with "now" (``env_speed.py --baseline``,
``eval_throughput.py``) run their measuring code in subprocesses whose ``tdhd_rl`` is imported
from a checkout of each revision: the working tree for "now", a ``git worktree`` of the baseline
commit (kept under ``$TMPDIR/tdhd_rl-rev-<sha>``, reused by later runs). Repeats alternate
between the two so the machine's noise hits both alike; compare medians.

>>> tree = checkout("HEAD~3")                        # doctest: +SKIP
>>> run_json(tree, [sys.executable, "benchmarks/env_speed.py", "--rate-only"])   # doctest: +SKIP
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

__all__ = ["REPO", "checkout", "resolve", "run_json"]

REPO = Path(__file__).resolve().parents[1]


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], check=True, capture_output=True, text=True).stdout.strip()


def resolve(rev: str) -> str:
    """The full commit id of ``rev``; a clear error when git does not know it."""
    try:
        return _git("rev-parse", "--verify", f"{rev}^{{commit}}")
    except subprocess.CalledProcessError as err:
        raise SystemExit(f"unknown revision {rev!r} (git rev-parse: {err.stderr.strip()})") from None


def checkout(rev: str) -> Path:
    """A directory holding the tree of ``rev`` (the working tree itself for ``"WORKTREE"``)."""
    if rev == "WORKTREE":
        return REPO
    sha = resolve(rev)
    path = Path(tempfile.gettempdir()) / f"tdhd_rl-rev-{sha[:12]}"
    if not (path / "tdhd_rl").is_dir():
        subprocess.run(["git", "-C", str(REPO), "worktree", "prune"], check=True, capture_output=True)
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "--force", str(path), sha],
                       check=True, capture_output=True)
    return path


def run_json(tree: Path, argv: list[str], *, timeout: float | None = None) -> dict:
    """Run ``argv`` with ``tdhd_rl`` imported from ``tree``; return the JSON its last line prints."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
    proc = subprocess.run(argv, cwd=str(tree), env=env, capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        sys.stderr.write(proc.stderr[-4000:])
        raise SystemExit(f"{' '.join(argv)} failed in {tree} (exit {proc.returncode})")
    lines = [ln for ln in proc.stdout.splitlines() if ln.strip()]
    try:
        return json.loads(lines[-1])
    except (IndexError, json.JSONDecodeError):
        raise SystemExit(f"{' '.join(argv)} in {tree} printed no JSON result; its output ended:\n{proc.stdout[-2000:]}") from None
