"""The needle suite: reach, pick, regrasp, with the paper's success definitions.

- reach: the left TCP is within 5 mm of the needle midpoint and the midpoint lies inside the
  planar projection of the two jaws onto the phantom surface;
- pick: the needle is securely grasped by the left arm, lifted above the phantom surface (its
  midpoint at least ``LIFT_CLEARANCE`` above it) and held in its original curvature direction
  (the arc plane has not turned over: its normal keeps a positive dot product with the normal
  it had on the phantom, and so does the curvature direction midpoint -> centre);
- regrasp: after the left pick, the right arm holds the needle, the left has released it, and
  the needle is still above the phantom (it was not dropped in the transition).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tdhd_rl.envs.geometry import quat_rotate
from tdhd_rl.envs.scene import SurgicalScene

__all__ = ["LIFT_CLEARANCE", "NEEDLE_TASKS", "REACH_TOLERANCE", "TaskSpec", "needle_frame", "stage_success"]

REACH_TOLERANCE = 0.005  #: [m] TCP to needle midpoint
LIFT_CLEARANCE = 0.01  #: [m] needle midpoint above the phantom surface


@dataclass(frozen=True)
class TaskSpec:
    """A task env: the stages it runs (success keys, in order) and the stages an expert runs
    during reset to produce the state its predecessor leaves."""

    name: str
    suite: str
    stages: tuple[str, ...]
    setup_stages: tuple[str, ...] = ()
    max_steps: int = 150


NEEDLE_TASKS = {
    "needle_reach": TaskSpec("needle_reach", "needle", ("reach",), (), 150),
    "needle_pick": TaskSpec("needle_pick", "needle", ("pick",), ("reach",), 150),
    "needle_regrasp": TaskSpec("needle_regrasp", "needle", ("regrasp",), ("reach", "pick"), 240),
    "needle": TaskSpec("needle", "needle", ("reach", "pick", "regrasp"), (), 540),
}


def needle_frame(scene: SurgicalScene) -> dict:
    """Midpoint, its tangent, the arc plane normal and the curvature direction (world frame)."""
    pos, quat = scene.needle_pose()
    mid, tangent = scene.needle_point(0.0)
    return {
        "midpoint": mid,
        "tangent": tangent,
        "normal": quat_rotate(quat, [0.0, 0.0, 1.0]),
        "curvature": quat_rotate(quat, [-1.0, 0.0, 0.0]),
        "position": pos,
        "quat": quat,
    }


def _lifted(scene: SurgicalScene, frame: dict) -> bool:
    return float(frame["midpoint"][2]) > scene.cfg.surface_z + LIFT_CLEARANCE


def stage_success(stage: str, scene: SurgicalScene, reference: dict) -> bool:
    """The predicate of ``stage`` now. ``reference`` holds the needle frame at episode start."""
    frame = needle_frame(scene)
    if stage == "reach":
        tcp, _ = scene.tcp_pose("left")
        return bool(
            np.linalg.norm(tcp - frame["midpoint"]) < REACH_TOLERANCE
            and scene.midpoint_in_jaw_projection("left", frame["midpoint"])
        )
    if stage == "pick":
        upright = (
            float(np.dot(frame["normal"], reference["normal"])) > 0.0
            and float(np.dot(frame["curvature"], reference["curvature"])) > 0.0
        )
        return bool(scene.grasped("left") and _lifted(scene, frame) and upright)
    if stage == "regrasp":
        return bool(scene.grasped("right") and not scene.grasped("left") and _lifted(scene, frame))
    raise KeyError(f"unknown needle stage {stage!r}")
