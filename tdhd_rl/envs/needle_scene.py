"""The needle suite's scene: the platform with a curved suture needle on the pad and the grasp
model that holds it (force-limited, slipping under gravity's torque about the jaw axis).

>>> from tdhd_rl.envs.needle_scene import NeedleConfig, NeedleScene
>>> scene = NeedleScene(NeedleConfig(image_size=(8, 8)))   # doctest: +SKIP
>>> scene.reset(needle_xy=np.zeros(2), needle_yaw=0.0, phantom_xy=np.zeros(2))   # doctest: +SKIP
>>> scene.needle_point(0.0)[0]   # the midpoint, on the pad   # doctest: +SKIP
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from tdhd_rl.envs.geometry import quat_conj, quat_from_matrix, quat_mul, quat_rotate
from tdhd_rl.envs.platform import ARMS, SceneConfig
from tdhd_rl.envs.scene import SIM_SCALE, PlatformScene, world_read

__all__ = ["NeedleConfig", "NeedleGeometry", "NeedleScene"]


@dataclass
class NeedleGeometry:
    """A semicircular suture needle. In its own frame the arc is ``R (cos t, sin t, 0)`` for
    ``t`` in [-pi/2, pi/2]: the centre at the origin, the midpoint at ``(R, 0, 0)``, the arc plane
    normal along +z and the curvature direction (midpoint -> centre) along -x."""

    radius: float = 0.012  #: arc radius [m]
    wire_radius: float = 0.0005  #: [m]
    segments: int = 10
    mass: float = 0.01  #: [kg] (heavier than a real needle: Bullet is unstable below ~10 g)

    def point(self, t: float) -> np.ndarray:
        return np.array([self.radius * math.cos(t), self.radius * math.sin(t), 0.0])

    def tangent(self, t: float) -> np.ndarray:
        return np.array([-math.sin(t), math.cos(t), 0.0])


@dataclass
class NeedleConfig(SceneConfig):
    """The platform's settings plus the needle and its grasp model.

    Physics: 120 Hz (4 steps per control period) and 20 solver iterations, the cheapest setting
    under which every needle expert keeps its success rate (docs/envs.md, "Physics"); the
    platform's 240 Hz and 50 iterations cost 3x the time for no measured difference."""

    physics_hz: float = 120.0
    solver_iterations: int = 20
    needle: NeedleGeometry = field(default_factory=NeedleGeometry)
    #: grasp model: a grasp holds a torque up to grip_torque * cos(misalignment) about the jaw
    #: closing axis; beyond it the needle slips (rotates) at slip_rate per N m of excess
    grip_torque: float = 2e-4
    slip_rate: float = 2000.0
    max_grasp_misalignment: float = math.radians(35.0)


class NeedleScene(PlatformScene):
    """The platform with the needle: both arms carry the grasper instrument and either can hold
    the needle (the regrasp hands it from the left to the right)."""

    def __init__(self, config: NeedleConfig | None = None):
        super().__init__(config or NeedleConfig())

    # -- construction ---------------------------------------------------------------------------
    def _build_objects(self) -> None:
        self.needle = self._build_needle()
        self.graspable = self.needle

    def _build_needle(self) -> int:
        c, g, S = self.client, self.cfg.needle, SIM_SCALE
        ts = np.linspace(-math.pi / 2, math.pi / 2, g.segments + 1)
        positions, orientations, lengths = [], [], []
        for a, b in zip(ts[:-1], ts[1:]):
            pa, pb = g.point(a) * S, g.point(b) * S
            mid, d = (pa + pb) / 2, pb - pa
            z = d / np.linalg.norm(d)
            x = np.array([0.0, 0.0, 1.0])
            y = np.cross(z, x)
            positions.append(mid.tolist())
            orientations.append(quat_from_matrix(np.stack([x, y, z], axis=1)).tolist())
            lengths.append(float(np.linalg.norm(d)))
        n = g.segments
        col = c.createCollisionShapeArray(
            [p.GEOM_CAPSULE] * n, radii=[g.wire_radius * S] * n, lengths=lengths,
            collisionFramePositions=positions, collisionFrameOrientations=orientations,
        )
        vis = c.createVisualShapeArray(
            # drawn thicker than it collides, so it spans pixels at 64 x 64
            [p.GEOM_CYLINDER] * n, radii=[g.wire_radius * S * 3.0] * n, lengths=lengths,
            visualFramePositions=positions, visualFrameOrientations=orientations,
        )
        # PyBullet poses a base by its centre of mass: keep the offset to convert (needle_pose)
        self._needle_com = np.array([2 * g.radius / math.pi, 0.0, 0.0])
        body = c.createMultiBody(
            g.mass, col, vis, basePosition=[0, 0, 1], baseInertialFramePosition=(self._needle_com * S).tolist()
        )
        c.changeVisualShape(body, -1, rgbaColor=[0.1, 0.9, 0.2, 1])
        c.changeDynamics(body, -1, lateralFriction=0.9, spinningFriction=0.001, rollingFriction=0.0005)
        return body

    # -- state ------------------------------------------------------------------------------------
    def reset(self, *, needle_xy: np.ndarray, needle_yaw: float, phantom_xy: np.ndarray) -> None:
        """Arms home with jaws open, phantom and needle placed, no grasps."""
        super().reset(phantom_xy=phantom_xy)
        self.place_needle(needle_xy, needle_yaw)

    def place_needle(self, xy: np.ndarray, yaw: float) -> None:
        """Lay the needle flat on the phantom with its midpoint at ``xy`` and tangent at ``yaw``."""
        c, S, g = self.client, SIM_SCALE, self.cfg.needle
        quat = np.array(c.getQuaternionFromEuler([0, 0, yaw]))
        # frame origin (arc centre) such that the midpoint (R, 0, 0) lands on xy
        centre = np.array([xy[0], xy[1], 0.0]) - quat_rotate(quat, g.point(0.0))
        centre[2] = self.cfg.surface_z + g.wire_radius
        com = centre + quat_rotate(quat, self._needle_com)
        c.resetBasePositionAndOrientation(self.needle, (com * S).tolist(), quat.tolist())
        c.resetBaseVelocity(self.needle, [0, 0, 0], [0, 0, 0])

    def shift_phantom(self, dxy: np.ndarray) -> None:
        """Move the pad by ``dxy`` [m] (a disturbance); a needle lying loose on it moves along."""
        super().shift_phantom(dxy)
        if not any(self.grasped(side) for side in ARMS):
            c, S = self.client, SIM_SCALE
            pos, quat = c.getBasePositionAndOrientation(self.needle)
            c.resetBasePositionAndOrientation(self.needle, [pos[0] + S * dxy[0], pos[1] + S * dxy[1], pos[2]], quat)

    @world_read
    def needle_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Pose of the needle frame (origin at the arc centre, see :class:`NeedleGeometry`)."""
        com, quat = self.client.getBasePositionAndOrientation(self.needle)
        quat = np.array(quat)
        return np.array(com) / SIM_SCALE - quat_rotate(quat, self._needle_com), quat

    @world_read
    def needle_point(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """World position and tangent of the needle's arc at parameter ``t`` (0 = midpoint)."""
        pos, quat = self.needle_pose()
        g = self.cfg.needle
        return pos + quat_rotate(quat, g.point(t)), quat_rotate(quat, g.tangent(t))

    # -- grasp model ------------------------------------------------------------------------------
    def _update_objects(self) -> None:
        for side in ARMS:
            self._update_grasp(side)

    def _update_grasp(self, side: str) -> None:
        """Attach with both jaws in contact and closing; detach on opening; slip under torque."""
        c, arm, cfg = self.client, self.arms[side], self.cfg
        closing = self.targets[side]["jaw"] < 0.2
        if self.grasps[side] is not None:
            if not closing:
                self.release(side)
            else:
                self.grasps[side]["held_periods"] += 1
                self._slip(side)
            return
        if not closing or not all(self.jaw_contacts(side)):
            return
        tcp_pos, tcp_quat = self.tcp_pose(side)
        # misalignment: angle between the jaw closing axis and the plane normal to the wire
        t = self._closest_arc_parameter(tcp_pos)
        _, tangent = self.needle_point(t)
        closing_axis = quat_rotate(tcp_quat, [1.0, 0.0, 0.0])
        misalignment = math.asin(min(1.0, abs(float(np.dot(closing_axis, tangent)))))
        if misalignment > cfg.max_grasp_misalignment:
            return  # the jaws squeeze the wire out instead of holding it
        # the constraint's child frame is the needle's centre-of-mass frame (sim units)
        com_pos, com_quat = c.getBasePositionAndOrientation(self.needle)
        rel_pos, rel_quat = c.multiplyTransforms(
            *c.invertTransform((tcp_pos * SIM_SCALE).tolist(), tcp_quat.tolist()), com_pos, com_quat
        )
        cid = c.createConstraint(
            arm["body"], arm["tcp"], self.needle, -1, p.JOINT_FIXED, [0, 0, 0],
            parentFramePosition=rel_pos, childFramePosition=[0, 0, 0], parentFrameOrientation=rel_quat,
        )
        c.changeConstraint(cid, maxForce=200.0)
        for jaw in arm["jaws"]:
            c.setCollisionFilterPair(arm["body"], self.needle, jaw, -1, 0)
        self.grasps[side] = {
            "cid": cid, "rel_pos": np.array(rel_pos), "rel_quat": np.array(rel_quat),
            "t": t, "misalignment": misalignment, "held_periods": 0,
        }

    def held_periods(self, side: str) -> int:
        """Control periods ``side`` has held the needle since its grasp attached (0 when not holding)."""
        g = self.grasps[side]
        return 0 if g is None else int(g["held_periods"])

    def _closest_arc_parameter(self, world_point: np.ndarray) -> float:
        n_pos, n_quat = self.needle_pose()
        local = quat_rotate(quat_conj(n_quat), world_point - n_pos)
        return float(np.clip(math.atan2(local[1], local[0]), -math.pi / 2, math.pi / 2))

    def _slip(self, side: str) -> None:
        """Rotate the held needle about the jaw closing axis where gravity out-torques the grip."""
        c, cfg, g = self.client, self.cfg, self.grasps[side]
        tcp_pos, tcp_quat = self.tcp_pose(side)
        n_pos, n_quat = self.needle_pose()
        com = n_pos + quat_rotate(n_quat, [2 * cfg.needle.radius / math.pi, 0.0, 0.0])
        axis = quat_rotate(tcp_quat, [1.0, 0.0, 0.0])
        torque = float(np.dot(np.cross(com - tcp_pos, [0.0, 0.0, -9.81 * cfg.needle.mass]), axis))
        capacity = cfg.grip_torque * math.cos(g["misalignment"])
        excess = abs(torque) - capacity
        if excess <= 0 and not g.get("slip", 0.0):
            return
        angle = math.copysign(max(excess, 0.0) * cfg.slip_rate / cfg.control_hz, torque)
        angle += g.pop("slip", 0.0)
        # rotate the needle frame (relative to the TCP) about the TCP x axis
        rot = np.array(c.getQuaternionFromAxisAngle([1.0, 0.0, 0.0], angle))
        rel_pos = quat_rotate(rot, g["rel_pos"])
        rel_quat = quat_mul(rot, g["rel_quat"])
        g["rel_pos"], g["rel_quat"] = rel_pos, rel_quat
        # a constraint's parent frame cannot be changed in place: replace it
        c.removeConstraint(g["cid"])
        g["cid"] = c.createConstraint(
            self.arms[side]["body"], self.arms[side]["tcp"], self.needle, -1, p.JOINT_FIXED, [0, 0, 0],
            parentFramePosition=rel_pos.tolist(), childFramePosition=[0, 0, 0], parentFrameOrientation=rel_quat.tolist(),
        )
        c.changeConstraint(g["cid"], maxForce=200.0)
