"""What the repository itself tracks: a clean clone works on another machine."""
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_no_tracked_link_points_outside_the_repository():
    """A link to this machine's folders (e.g. ``data -> /work/data``) is dangling in a clean clone
    elsewhere, and the apps' default folders under it then cannot be made."""
    try:
        listing = subprocess.run(["git", "ls-files", "-s"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    links = [line.split("\t", 1)[1] for line in listing.splitlines() if line.startswith("120000 ")]
    outside = []
    for link in links:
        target = subprocess.run(["git", "cat-file", "-p", f":{link}"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        resolved = (ROOT / link).parent / target
        if Path(target).is_absolute() or not resolved.resolve().is_relative_to(ROOT.resolve()):
            outside.append(f"{link} -> {target}")
    assert not outside, f"tracked links to outside the repository: {outside}"
