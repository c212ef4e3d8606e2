"""Motion primitives of the scripted experts, shared by the suites' experts: smooth waypoint
motion of a TCP setpoint at the control rate, approach-and-grasp, hold, and packing the two arms'
commands into the 14-D action (:data:`~tdhd_rl.envs.tasks.spec.ACTION_LAYOUT`).

Every primitive reads the privileged state (numpy, true units) and returns ``(position,
quaternion, jaw)`` for one arm; the motion is planned from the setpoint, as a robot reports it.

>>> import numpy as np
>>> from tdhd_rl.envs.tasks.motion import toward
>>> toward(np.zeros(3), np.array([0.1, 0.0, 0.0]), 0.06)   # one control step at 6 cm/s
array([0.002, 0.   , 0.   ])
"""
from __future__ import annotations

import numpy as np

from tdhd_rl.envs.geometry import quat_rotate, tool_rotvec
from tdhd_rl.envs.platform import tool_orientation

__all__ = ["GRASP_HEIGHT", "JAW_CLOSED", "JAW_MIDDLE", "JAW_OPEN", "MAX_SPEED", "action", "approach", "hold", "jaw_quat", "toward"]

JAW_OPEN = 0.55
JAW_CLOSED = 0.0
JAW_MIDDLE = (JAW_CLOSED + JAW_OPEN) / 2  #: a jaw command below it closes, above it opens
#: TCP height above the wire centre when grasping [m]: the jaw tips stay clear of the pad
GRASP_HEIGHT = 0.0035
_DT = 1.0 / 30.0
MAX_SPEED = 0.07  #: [m/s] the experts' top TCP speed, scaled by the episode's speed factor


def jaw_quat(side: str, point: np.ndarray, tangent: np.ndarray, current_quat: np.ndarray) -> np.ndarray:
    """Nominal tool axis of the arm, jaw closing axis across the wire."""
    across = np.cross(tangent, [0.0, 0.0, 1.0])
    # the instrument is symmetric under a half turn about its axis: take the closer one
    if np.dot(across, quat_rotate(current_quat, [1.0, 0.0, 0.0])) < 0:
        across = -across
    return tool_orientation(side, float(point[0]), across)


def toward(current: np.ndarray, goal: np.ndarray, speed: float) -> np.ndarray:
    """One control step of ``current`` toward ``goal`` at ``speed`` [m/s]."""
    delta = goal - current
    dist = float(np.linalg.norm(delta))
    # slow down over the last 6 mm for a smooth, precise arrival
    step = min(dist, max(speed * min(1.0, dist / 0.006), 0.008) * _DT)
    return current if dist < 1e-9 else current + delta * (step / dist)


def approach(priv: dict, side: str, point: np.ndarray, tangent: np.ndarray, close: bool,
             height: float = GRASP_HEIGHT, open_jaw: float = JAW_OPEN, close_xy: float = 0.0008):
    """Hover above ``point``, descend with open jaws to ``height`` above it, close when there
    (if ``close``): the measured TCP within ``close_xy`` [m] of it sideways and at most 1 mm
    above the grasp height."""
    tcp, quat, jaw = priv[f"tcp_{side}_pos"], priv[f"tcp_{side}_quat"], priv[f"jaw_{side}"]
    # motion is planned from the current setpoint (as a robot reports it), not the measured
    # pose: stepping from the measurement would integrate the tracking error
    setpoint = priv[f"target_{side}_pos"]
    speed = MAX_SPEED * float(priv["style"][0])
    hover_z = point[2] + float(priv["style"][1])
    grasp = point + np.array([0.0, 0.0, height])
    goal_quat = jaw_quat(side, point, tangent, quat)
    xy_err = float(np.linalg.norm(tcp[:2] - grasp[:2]))
    if float(jaw.mean()) < 0.05:  # closed on nothing: open and start over
        return setpoint + np.array([0.0, 0.0, 0.002]), goal_quat, open_jaw
    if xy_err < close_xy and tcp[2] < grasp[2] + 0.001:
        return grasp, goal_quat, (JAW_CLOSED if close else open_jaw)
    if xy_err < 0.0015 or (xy_err < 0.003 and tcp[2] < hover_z - 0.004):
        # above the target (or already low and nearly there): descend, correcting sideways
        return toward(setpoint, grasp, speed * 0.7), goal_quat, open_jaw
    if tcp[2] < hover_z - 0.004:  # too low and off target: up first
        return toward(setpoint, np.array([setpoint[0], setpoint[1], hover_z]), speed), goal_quat, open_jaw
    return toward(setpoint, np.array([grasp[0], grasp[1], hover_z]), speed), goal_quat, open_jaw


def hold(priv: dict, side: str, pos=None, jaw=None):
    """Keep ``side``'s setpoint (or go to ``pos``) and orientation, its jaws as they are (or ``jaw``)."""
    return (
        priv[f"target_{side}_pos"] if pos is None else pos,
        priv[f"tcp_{side}_quat"],
        float(priv[f"jaw_{side}"].mean()) if jaw is None else jaw,
    )


def action(left, right) -> np.ndarray:
    """The 14-D action of two ``(position, quaternion, jaw)`` arm commands, left first."""
    out = []
    for pos, quat, jaw in (left, right):
        out.extend([*pos, *tool_rotvec(quat), jaw])
    return np.array(out, dtype=np.float32)
