"""The arm model the hardware env computes with: vectorized forward kinematics (numpy, read
from the URDF) for the safety filter's workspace check, and PyBullet inverse kinematics that
is the simulated scene's own, so a TCP command means the same joint targets on the robot as in
simulation.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from tdhd_rl.envs.geometry import quat_from_matrix
from tdhd_rl.envs.platform import ARMS, SceneConfig
from tdhd_rl.envs.scene import ARM_JOINTS, ASSET, PlatformScene

__all__ = ["ArmKinematics"]


def _rpy_matrix(rpy) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def _axis_angle(axis: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] about the unit ``axis`` by angles ``q`` [...]."""
    x, y, z = axis
    c, s = np.cos(q), np.sin(q)
    C = 1.0 - c
    m = np.empty(q.shape + (3, 3))
    m[..., 0, 0] = c + x * x * C
    m[..., 0, 1] = x * y * C - z * s
    m[..., 0, 2] = x * z * C + y * s
    m[..., 1, 0] = y * x * C + z * s
    m[..., 1, 1] = c + y * y * C
    m[..., 1, 2] = y * z * C - x * s
    m[..., 2, 0] = z * x * C - y * s
    m[..., 2, 1] = z * y * C + x * s
    m[..., 2, 2] = c + z * z * C
    return m


class ArmKinematics:
    """Kinematic model of both arms, in the world frame of the simulated scene (true scale).

    Args:
        urdf: the arm + instrument URDF (default: the project's RM65 model).
        config: scene geometry (arm base placement); default :class:`SceneConfig`.
        tcp_link: the link whose origin is the TCP.
    """

    def __init__(self, urdf: str | Path = ASSET, config: SceneConfig | None = None, *, tcp_link: str = "tcp"):
        self.urdf = Path(urdf)
        self.cfg = config or SceneConfig()
        self._chain = self._parse_chain(self.urdf, tcp_link)
        self.lower = np.array([j["lower"] for j in self._chain if j["movable"]])
        self.upper = np.array([j["upper"] for j in self._chain if j["movable"]])
        if len(self.lower) != 6:
            raise ValueError(f"{self.urdf}: expected 6 revolute joints from base to {tcp_link!r}, found {len(self.lower)}")
        self.bases = {}
        for side, (x, yaw) in zip(ARMS, ((-self.cfg.base_offset, 0.0), (self.cfg.base_offset, math.pi))):
            T = np.eye(4)
            T[:3, :3] = _rpy_matrix((0.0, 0.0, yaw))
            T[:3, 3] = (x, 0.0, 0.0)
            self.bases[side] = T
        self._ik_scene: PlatformScene | None = None

    @staticmethod
    def _parse_chain(urdf: Path, tcp_link: str) -> list[dict]:
        root = ET.parse(urdf).getroot()
        by_child = {}
        for j in root.findall("joint"):
            origin = j.find("origin")
            xyz = [float(v) for v in (origin.get("xyz", "0 0 0") if origin is not None else "0 0 0").split()]
            rpy = [float(v) for v in (origin.get("rpy", "0 0 0") if origin is not None else "0 0 0").split()]
            axis_el = j.find("axis")
            axis = np.array([float(v) for v in (axis_el.get("xyz") if axis_el is not None else "1 0 0").split()])
            limit = j.find("limit")
            by_child[j.find("child").get("link")] = {
                "name": j.get("name"), "parent": j.find("parent").get("link"),
                "movable": j.get("type") in ("revolute", "continuous"),
                "xyz": np.array(xyz), "rot": _rpy_matrix(rpy), "axis": axis / np.linalg.norm(axis),
                "lower": float(limit.get("lower", -math.pi)) if limit is not None else -math.pi,
                "upper": float(limit.get("upper", math.pi)) if limit is not None else math.pi,
            }
        chain, link = [], tcp_link
        while link in by_child:
            chain.append(by_child[link])
            link = by_child[link]["parent"]
        chain.reverse()
        names = [j["name"] for j in chain if j["movable"]]
        if names[: len(ARM_JOINTS)] != list(ARM_JOINTS):
            raise ValueError(f"{urdf}: the chain to {tcp_link!r} moves {names}, expected {list(ARM_JOINTS)}")
        return chain

    def fk(self, side: str, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position [..., 3] [m] and rotation matrix [..., 3, 3] for joints [..., 6] [rad]."""
        q = np.asarray(joints, dtype=float)
        batch = q.shape[:-1]
        R = np.broadcast_to(self.bases[side][:3, :3], batch + (3, 3)).copy()
        t = np.broadcast_to(self.bases[side][:3, 3], batch + (3,)).copy()
        i = 0
        for j in self._chain:
            t = t + np.einsum("...ij,j->...i", R, j["xyz"])
            R = R @ j["rot"]
            if j["movable"]:
                R = R @ _axis_angle(j["axis"], q[..., i])
                i += 1
        return t, R

    def tcp_pose(self, side: str, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position [m] and quaternion (x, y, z, w) of one joint configuration."""
        pos, R = self.fk(side, np.asarray(joints, dtype=float).reshape(6))
        return pos, quat_from_matrix(R)

    def _scene(self) -> PlatformScene:
        """The private scene whose arms IK solves on (built on first use; never stepped): the
        bare platform, as IK reads the arms only."""
        if self._ik_scene is None:
            self._ik_scene = PlatformScene(SceneConfig(image_size=(8, 8), base_offset=self.cfg.base_offset))
        return self._ik_scene

    def ik(self, side: str, joints: np.ndarray, pos, quat) -> np.ndarray:
        """Joint targets [rad] reaching the TCP pose (``pos`` [m], quaternion ``quat``),
        starting from ``joints`` (the measured configuration), with the simulated scene's own
        solver (:meth:`PlatformScene.solve_ik`), so the same command gives the same targets
        as in simulation."""
        scene = self._scene()
        c, arm = scene.client, scene.arms[side]
        for j, q in zip(arm["arm_joints"], np.asarray(joints, dtype=float).reshape(6)):
            c.resetJointState(arm["body"], j, float(q))
        return np.array(scene.solve_ik(side, pos, quat))

    def home(self, side: str) -> np.ndarray:
        """The scene's home joint configuration of ``side`` (TCP over the pad, tool down)."""
        return np.array(self._scene().arms[side]["home"])

    def close(self) -> None:
        if self._ik_scene is not None:
            self._ik_scene.close()
            self._ik_scene = None
