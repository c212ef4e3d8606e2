"""The needle suite: reach, pick, regrasp, with the paper's success definitions.

- reach: the left TCP is within 5 mm of the needle midpoint and the midpoint lies inside the
  planar projection of the two jaws onto the phantom surface;
- pick: the needle is securely grasped by the left arm, lifted above the phantom surface (its
  midpoint at least ``LIFT_CLEARANCE`` above it) and held in its original curvature direction
  (the arc plane has not turned over: its normal keeps a positive dot product with the normal
  it had on the phantom, and so does the curvature direction midpoint -> centre);
- regrasp: after the left pick, the right arm holds the needle, the left has released it, and
  the needle is still above the phantom (it was not dropped in the transition).

:data:`NEEDLE` is the suite object; the scene is :mod:`tdhd_rl.envs.needle_scene`.

>>> from tdhd_rl.envs.tasks.needle import NEEDLE
>>> NEEDLE.stages, NEEDLE.style
(('reach', 'pick', 'regrasp'), ('speed', 'hover', 'handover'))
"""
from __future__ import annotations

import math

import numpy as np

from tdhd_rl.envs.geometry import quat_rotate
from tdhd_rl.envs.platform import tool_orientation
from tdhd_rl.envs.tasks.motion import JAW_CLOSED, JAW_OPEN, MAX_SPEED, action, approach, hold, jaw_quat, toward
from tdhd_rl.envs.tasks.spec import REACH_TOLERANCE, TaskSpec
from tdhd_rl.envs.tasks.suite import Suite

__all__ = ["GRASP_DWELL", "LIFT_CLEARANCE", "NEEDLE", "NEEDLE_TRACKED_LAYOUT", "NEEDLE_TASKS", "NeedleSuite", "expert_action", "needle_frame", "stage_success"]

LIFT_CLEARANCE = 0.01  #: [m] needle midpoint above the phantom surface
#: control periods the pick expert holds still after its grasp attaches (both jaws on the wire,
#: two to three periods into the closure) before it lifts: the jaws close fully at the wire, and a
#: learned chunk that times the closure a period or two off (open loop) still closes there
GRASP_DWELL = 6

#: ``("observation", "tracked")`` of the needle suite (``observation="state"``): what a needle
#: tracker reports, three keypoints on the arc in the world frame [m]: its midpoint, its tip (arc
#: parameter +pi/2) and its swaged end (-pi/2, where the suture attaches); 9 floats
NEEDLE_TRACKED_LAYOUT = (("midpoint", 3), ("tip", 3), ("swage", 3))


def needle_frame(scene) -> dict:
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


def _lifted(scene, frame: dict) -> bool:
    return float(frame["midpoint"][2]) > scene.cfg.surface_z + LIFT_CLEARANCE


def stage_success(stage: str, scene, reference: dict) -> bool:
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


def expert_action(priv: dict, stage: str) -> np.ndarray:
    """14-D action for ``stage`` ("reach", "pick" or "regrasp") from the privileged state."""
    speed = MAX_SPEED * float(priv["style"][0])
    grasped_left, grasped_right = bool(priv["grasped"][0]), bool(priv["grasped"][1])
    surface = float(priv["surface_z"][0])
    right = hold(priv, "right", jaw=JAW_OPEN)
    if stage in ("reach", "pick"):
        if grasped_left and stage == "pick" and float(priv["held_periods"][0]) < GRASP_DWELL:
            left = hold(priv, "left", jaw=JAW_CLOSED)  # hold still while the jaws close on the wire
        elif grasped_left and stage == "pick":
            tcp = priv["target_left_pos"]
            left = hold(priv, "left", toward(tcp, np.array([tcp[0], tcp[1], surface + 0.04]), speed), JAW_CLOSED)
        else:
            left = approach(priv, "left", priv["left_grasp_point"], priv["left_grasp_tangent"], close=stage == "pick")
    elif stage == "regrasp":
        tcp_l = priv["target_left_pos"]
        handover = np.array([0.0, 0.0, surface + float(priv["style"][2])])
        if grasped_left and not grasped_right:
            # present the needle with its tangent along x, so its free end points at the
            # right arm and the two instruments stay apart
            current = priv["tcp_left_quat"]
            across = np.array([0.0, 1.0, 0.0])
            if np.dot(across, quat_rotate(current, [1.0, 0.0, 0.0])) < 0:
                across = -across
            left = (toward(tcp_l, handover, speed * 0.5), tool_orientation("left", handover[0], across), JAW_CLOSED)
            tangent = priv["left_grasp_tangent"]
            aligned = abs(float(tangent[0])) > 0.97 * float(np.linalg.norm(tangent[:2]))
            held_still = aligned and np.linalg.norm(priv["tcp_left_pos"] - handover) < 0.004
            if held_still:
                # the held needle sways (slips, actuation noise): close within 1.5 mm, across the
                # wire the open jaws still take it
                right = approach(priv, "right", priv["right_grasp_point"], priv["right_grasp_tangent"], close=True,
                                 close_xy=0.0015)
            else:  # wait above the end it will take, jaws open and turned across it
                point = priv["right_grasp_point"]
                hover = point + np.array([0.0, 0.0, float(priv["style"][1])])
                right = (toward(priv["target_right_pos"], hover, speed),
                         jaw_quat("right", point, priv["right_grasp_tangent"], priv["tcp_right_quat"]), JAW_OPEN)
        elif grasped_right:
            left = hold(priv, "left", jaw=JAW_OPEN)  # release, stay put
            right = hold(priv, "right", jaw=JAW_CLOSED)
        else:  # dropped: nothing scripted recovers a needle lying loose; open and wait
            left, right = hold(priv, "left", jaw=JAW_OPEN), hold(priv, "right", jaw=JAW_OPEN)
    else:
        raise KeyError(f"no needle expert for stage {stage!r}")
    return action(left, right)


class NeedleSuite(Suite):
    """The needle suite's simulation: :class:`~tdhd_rl.envs.needle_scene.NeedleScene`, the
    needle laid flat at a random place and yaw on the pad, the held needle slipping in the jaws
    (``Disturbances.needle_slip``) and :func:`expert_action`.

    Privileged extras: ``left_grasp_point`` / ``left_grasp_tangent`` (on the arc at the
    episode's left grasp offset, near the midpoint), ``right_grasp_point`` /
    ``right_grasp_tangent`` (at the right offset, on the arc's end on the right arm's side),
    ``needle_pos`` / ``needle_quat`` (the needle frame) and ``midpoint``."""

    def make_scene(self, *, image_size):
        from tdhd_rl.envs.needle_scene import NeedleConfig, NeedleScene

        return NeedleScene(NeedleConfig(image_size=tuple(image_size)))

    def place(self, scene, rng, randomization, *, phantom_xy, **trial) -> None:
        r = randomization
        scene.reset(
            needle_xy=phantom_xy + rng.uniform(-r.needle_xy, r.needle_xy, 2),
            needle_yaw=float(rng.uniform(-r.needle_yaw, r.needle_yaw)),
            phantom_xy=phantom_xy,
        )

    def frame(self, scene) -> dict:
        return needle_frame(scene)

    def stage_success(self, stage, scene, reference) -> bool:
        return stage_success(stage, scene, reference)

    def privileged(self, scene, *, grasp_t) -> dict[str, np.ndarray]:
        out = {}
        out["left_grasp_point"], out["left_grasp_tangent"] = scene.needle_point(grasp_t[0])
        # the right arm takes the end of the arc on its own side (+x), clear of the left jaws
        t = grasp_t[1]
        if scene.needle_point(-t)[0][0] > scene.needle_point(t)[0][0]:
            t = -t
        out["right_grasp_point"], out["right_grasp_tangent"] = scene.needle_point(t)
        out["needle_pos"], out["needle_quat"] = scene.needle_pose()
        out["midpoint"] = scene.needle_point(0.0)[0]
        out["held_periods"] = np.array([scene.held_periods(side) for side in ("left", "right")], dtype=np.float32)
        return out

    def disturb_grasp(self, scene, side, rng, disturbances) -> None:
        d = disturbances
        # the draw happens only where a slip can happen, so runs without slip draw nothing here
        if d.needle_slip and scene.grasped(side) and rng.random() < d.needle_slip:
            scene.grasps[side]["slip"] = float(rng.normal(0.0, d.slip_angle))

    def expert_action(self, priv, stage) -> np.ndarray:
        return expert_action(priv, stage)

    tracked_layout = NEEDLE_TRACKED_LAYOUT
    #: both arms grasp near the midpoint (the left one there, the right one on the arc beside it)
    object_frame = (("left_pos", "midpoint"), ("right_pos", "midpoint"))

    def tracked_measure(self, scene) -> tuple[np.ndarray, np.ndarray]:
        half = math.pi / 2
        points = np.stack([scene.needle_point(0.0)[0], scene.needle_point(half)[0], scene.needle_point(-half)[0]])
        return points, np.zeros(0)

    def tracked_state(self, points, counts) -> np.ndarray:
        return np.asarray(points, dtype=np.float64).reshape(9)


NEEDLE = NeedleSuite(
    name="needle",
    instructions={
        "reach": "move the left instrument to the needle midpoint",
        "pick": "grasp the needle with the left instrument and lift it",
        "regrasp": "hand the needle over to the right instrument",
    },
    tasks=(
        TaskSpec("needle_reach", "needle", ("reach",), (), 150),
        TaskSpec("needle_pick", "needle", ("pick",), ("reach",), 150),
        TaskSpec("needle_regrasp", "needle", ("regrasp",), ("reach", "pick"), 240),
        TaskSpec("needle", "needle", ("reach", "pick", "regrasp"), (), 540),
    ),
    #: speed factor, hover height above the grasp point [m], handover height above the pad [m]
    style=("speed", "hover", "handover"),
)
NEEDLE_TASKS = NEEDLE.tasks
