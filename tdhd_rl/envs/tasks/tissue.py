"""The tissue suite: reach, lift, resection, with the paper's success definitions.

- reach: the left TCP is within 5 mm of the lesion point (the top centre of the nodule) and
  the point lies inside the planar projection of the two jaws;
- lift: the left grasper holds the lesion, has held it for ``STABLE_STEPS`` control steps,
  and the lesion's underside is at least ``LIFT_CLEARANCE`` above the phantom surface
  (deformation and elongation of the phantom are allowed; they are measured at
  ``("privileged", "deformation")`` and ``("privileged", "strain")``);
- resection: every connection of the lesion has been cut by the scissors (none torn), and the
  severed lesion, still held, has been lifted further, to ``RESECTION_CLEARANCE``, so nothing
  attaches it any more.

The scene model (membrane, connections, cutting, tearing) is in
:mod:`tdhd_rl.envs.tissue_scene`.
"""
from __future__ import annotations

import numpy as np

from tdhd_rl.envs.tasks.needle import REACH_TOLERANCE, TaskSpec

__all__ = ["LIFT_CLEARANCE", "RESECTION_CLEARANCE", "STABLE_STEPS", "TISSUE_STAGES", "TISSUE_TASKS", "stage_success"]

LIFT_CLEARANCE = 0.005  #: [m] lesion underside above the phantom surface
RESECTION_CLEARANCE = 0.02  #: [m] the severed lesion's underside above the surface
STABLE_STEPS = 5  #: control steps the grasp must have held
TISSUE_STAGES = ("reach", "lift", "resection")

TISSUE_TASKS = {
    "tissue_reach": TaskSpec("tissue_reach", "tissue", ("reach",), (), 150),
    "tissue_lift": TaskSpec("tissue_lift", "tissue", ("lift",), ("reach",), 150),
    "tissue_resection": TaskSpec("tissue_resection", "tissue", ("resection",), ("reach", "lift"), 300),
    "tissue": TaskSpec("tissue", "tissue", TISSUE_STAGES, (), 600),
}


def lesion_frame(scene) -> dict:
    pos, quat = scene.lesion_pose()
    return {"position": pos, "quat": quat, "point": scene.lesion_point(),
            "underside": float(pos[2] - scene.cfg.lesion_size[2] / 2)}


def stage_success(stage: str, scene, reference: dict) -> bool:
    """The predicate of ``stage`` now (``reference``: the lesion frame at episode start)."""
    frame = lesion_frame(scene)
    surface = scene.cfg.surface_z
    if stage == "reach":
        tcp, _ = scene.tcp_pose("left")
        return bool(
            np.linalg.norm(tcp - frame["point"]) < REACH_TOLERANCE
            and scene.midpoint_in_jaw_projection("left", frame["point"])
        )
    held = scene.grasped("left") and scene.grasp_steps("left") >= STABLE_STEPS
    if stage == "lift":
        return bool(held and frame["underside"] > surface + LIFT_CLEARANCE)
    if stage == "resection":
        return bool(
            held and not scene.connections and scene.tears == 0
            and frame["underside"] > surface + RESECTION_CLEARANCE
        )
    raise KeyError(f"unknown tissue stage {stage!r}")
