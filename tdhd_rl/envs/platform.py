"""The dual-arm platform's constants, geometry settings and tool frames, without PyBullet.

What the task specs, the hardware env and the scripted experts need to know about the
platform (the arms, the jaw range, the workspace box, the nominal tool orientation) lives here,
so they read it without importing the simulator; :mod:`tdhd_rl.envs.scene` builds the
simulated platform from the same :class:`SceneConfig`.

>>> from tdhd_rl.envs.platform import ARMS, JAW_LIMIT, SceneConfig
>>> ARMS, JAW_LIMIT, SceneConfig().substeps
(('left', 'right'), 0.7, 8)
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tdhd_rl.envs.geometry import quat_from_matrix

__all__ = ["ARMS", "HOME_TCP", "JAW_LIMIT", "SceneConfig", "tool_axis", "tool_orientation"]

ARMS = ("left", "right")
JAW_LIMIT = 0.7  # rad, each jaw's opening range [0, JAW_LIMIT]
#: home TCP position per arm [m]
HOME_TCP = {"left": (-0.05, 0.0, 0.09), "right": (0.05, 0.0, 0.09)}


@dataclass
class SceneConfig:
    """Platform geometry, control and camera settings (true scale): the arms, the phantom pad,
    the cameras and the Cartesian command limits. A suite's scene extends it with its objects
    (:class:`~tdhd_rl.envs.needle_scene.NeedleConfig`, :class:`~tdhd_rl.envs.tissue_scene.TissueConfig`)."""

    image_size: tuple[int, int] = (64, 64)  #: (height, width) of every camera
    control_hz: float = 30.0
    physics_hz: float = 240.0
    solver_iterations: int = 50  #: Bullet's constraint-solver iterations per physics step
    #: iterations of Bullet's IK per arm and control step, warm-started from the measured joints
    #: (each control step re-solves from where the arm is, so the loop converges across steps)
    ik_iterations: int = 10
    #: world positions of the arm bases; the left arm faces +x, the right arm faces -x
    base_offset: float = 0.40
    phantom_size: tuple[float, float, float] = (0.16, 0.16, 0.02)
    phantom_stiffness: float = 3000.0  #: contact stiffness of the compliant pad (sim units)
    phantom_damping: float = 50.0
    #: Cartesian workspace box for TCP targets [m]
    workspace_low: tuple[float, float, float] = (-0.12, -0.12, 0.021)
    workspace_high: tuple[float, float, float] = (0.12, 0.12, 0.20)
    max_speed: float = 0.08  #: TCP translational speed limit [m/s]
    max_angular_speed: float = 1.5  #: TCP rotational speed limit [rad/s]
    max_jaw_speed: float = 4.0  #: jaw opening speed limit [rad/s]
    exterior_eye: tuple[float, float, float] = (0.0, -0.15, 0.17)
    exterior_target: tuple[float, float, float] = (0.0, 0.0, 0.03)
    fov: float = 50.0  #: vertical field of view of every camera [deg]

    @property
    def substeps(self) -> int:
        return int(round(self.physics_hz / self.control_hz))

    @property
    def surface_z(self) -> float:
        return self.phantom_size[2]


def tool_axis(side: str, x: float) -> np.ndarray:
    """Nominal tool axis (shaft -> jaw tips) of an arm whose TCP is at world ``x``.

    The shaft comes in from the arm's own side, tilted from vertical by 20 deg + 10 deg *
    u / 0.10 m (u = x for the left arm, -x for the right), the range over which IK is validated
    (tests/test_arm_asset.py). Tilted shafts keep the two instruments' motor packs apart when
    their jaws meet at a handover.
    """
    sign = 1.0 if side == "left" else -1.0
    beta = math.radians(20.0 + 10.0 * float(np.clip(sign * x, -0.1, 0.1)) / 0.10)
    return np.array([sign * math.sin(beta), 0.0, -math.cos(beta)])


def tool_orientation(side: str, x: float, across: np.ndarray) -> np.ndarray:
    """Quaternion with the jaw closing axis along the horizontal ``across`` and the tool axis
    as close to the nominal one as that allows (its component along ``across`` removed, so
    both jaws sit at the same height above the pad)."""
    xa = np.array([across[0], across[1], 0.0], dtype=float)
    xa /= max(np.linalg.norm(xa), 1e-9)
    z = tool_axis(side, x)
    z = z - np.dot(z, xa) * xa
    z /= np.linalg.norm(z)
    return quat_from_matrix(np.stack([xa, np.cross(z, xa), z], axis=1))
