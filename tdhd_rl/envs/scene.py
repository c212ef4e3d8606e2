"""The dual-arm surgical platform in PyBullet: two RM65-class arms with dVRK-style
instruments, a compliant phantom pad, cameras, a safety layer and the bookkeeping of grasps.

:class:`PlatformScene` holds no task object: a suite's scene adds its objects to it
(:class:`~tdhd_rl.envs.needle_scene.NeedleScene`: the suture needle;
:class:`~tdhd_rl.envs.tissue_scene.TissueScene`: the membrane, the lesion and the scissors)
through the hooks :meth:`PlatformScene._build_objects` and :meth:`PlatformScene._update_objects`.

Units. Everything this module takes or returns is in metres, radians and seconds at true scale.
Inside, the simulation runs at ``SIM_SCALE`` x scale (as SurRoL does) because millimetre
contacts are fragile in Bullet at true scale; the conversion happens here and nowhere else.
"""
from __future__ import annotations

import contextlib
import ctypes
import functools
import math
import os
import sys
from pathlib import Path

import numpy as np
import pybullet as p
from pybullet_utils import bullet_client

from tdhd_rl.envs.geometry import convex_hull_contains, limit_rotation, quat_to_matrix, tool_quat
from tdhd_rl.envs.platform import ARMS, HOME_TCP, JAW_LIMIT, SceneConfig, tool_axis, tool_orientation

_libc = ctypes.CDLL(None)


@contextlib.contextmanager
def _silence_stdout():
    """PyBullet's C code prints a banner on connect; keep it off the process's stdout."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # stdout replaced (pytest capture, notebooks)
        yield
        return
    sys.stdout.flush()
    saved = os.dup(fd)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), fd)
        try:
            yield
        finally:
            _libc.fflush(None)  # C stdio buffers what it printed: flush it to /dev/null
            os.dup2(saved, fd)
            os.close(saved)


__all__ = [
    "ARMS", "ASSET", "JAW_LIMIT", "PlatformScene", "SIM_SCALE", "SceneConfig", "VersionedClient", "shape_tcp_command",
    "tool_axis", "tool_orientation", "world_read",
]


class VersionedClient(bullet_client.BulletClient):
    """A ``BulletClient`` that counts the calls that may change the world.

    :attr:`version` goes up on every call except the pure reads in :attr:`READS` (queries of
    poses, joint states, contacts, shapes and meshes, camera images and the transform math), so
    a read made twice with no change in between (:func:`world_read`) need not reach Bullet
    again. Bound functions are kept on the instance after the first look-up (the base class
    builds a ``functools.partial`` on every attribute access).
    """

    READS = frozenset({
        "getLinkState", "getLinkStates", "getJointState", "getJointStates", "getJointStatesMultiDof",
        "getBasePositionAndOrientation", "getBaseVelocity", "getContactPoints", "getClosestPoints",
        "getCollisionShapeData", "getVisualShapeData", "getMeshData", "getAABB", "getNumJoints", "getJointInfo",
        "getBodyInfo", "getNumBodies", "getBodyUniqueId", "getDynamicsInfo", "getNumConstraints",
        "getConstraintInfo", "getConstraintState", "getCameraImage", "computeViewMatrix",
        "computeProjectionMatrixFOV", "getQuaternionFromEuler", "getEulerFromQuaternion", "getMatrixFromQuaternion",
        "getQuaternionFromAxisAngle", "getAxisAngleFromQuaternion", "getDifferenceQuaternion", "multiplyTransforms",
        "invertTransform", "getAPIVersion", "getConnectionInfo", "isConnected",
    })

    def __init__(self, *args, **kwargs):
        self.version = 0
        super().__init__(*args, **kwargs)

    def __getattr__(self, name):
        attribute = super().__getattr__(name)
        if not callable(attribute) or name == "disconnect":  # disconnect resets the client id
            return attribute
        if name not in self.READS:
            call = attribute

            @functools.wraps(call)
            def attribute(*args, **kwargs):
                self.version += 1
                return call(*args, **kwargs)

        self.__dict__[name] = attribute
        return attribute


def _copied(value):
    if isinstance(value, np.ndarray):
        return value.copy()
    if isinstance(value, tuple):
        return tuple(_copied(v) for v in value)
    return value


def world_read(method):
    """Memoize a scene query until the world next changes (:attr:`VersionedClient.version`).

    For methods whose result depends on the simulation state and hashable arguments only;
    every call returns a fresh copy of the arrays, so callers may modify what they get.
    """
    name = method.__name__

    @functools.wraps(method)
    def read(self, *args):
        memo = self._reads
        if memo.get(None) != self.client.version:
            memo.clear()
            memo[None] = self.client.version
        key = (name, *args)
        try:
            value = memo[key]
        except KeyError:
            value = memo[key] = method(self, *args)
        return _copied(value)

    return read

SIM_SCALE = 5.0
ASSET = Path(__file__).parent / "assets" / "rm65_instrument.urdf"
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 7))
JAW_JOINTS = ("jaw1_joint", "jaw2_joint")


# IK seed: tool 20 deg from vertical over the centre with the bases 0.40 m out, elbow up
# (tests/test_arm_asset.py); the scene solves its own home pose from it.
IK_SEED = (0.0, 0.2845, 1.4967, 0.0, 1.0113, -1.5708)
#: the eight corners of a unit box, as signs of its half extents (x slowest)
_BOX_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)


class PlatformScene:
    """One PyBullet world (DIRECT mode) with the dual-arm platform and no task object.

    It moves the arms to safety-filtered TCP targets, keeps the grasps the suite's scene makes
    and renders cameras. A suite's scene subclasses it and adds its objects: it builds them in
    :meth:`_build_objects` (after the pad, before the arms: body creation order is part of what
    an episode simulates), sets :attr:`graspable` (the body the jaws close on) and updates its
    grasp model in :meth:`_update_objects`, called after every control period's physics.

    >>> scene = PlatformScene(SceneConfig(image_size=(8, 8)))   # doctest: +SKIP
    >>> scene.reset(phantom_xy=np.zeros(2)); scene.step_physics()   # doctest: +SKIP
    """

    #: the body the grasp model attaches to (none on the bare platform)
    graspable: int | None = None

    def __init__(self, config: SceneConfig | None = None):
        self.cfg = config or SceneConfig()
        with _silence_stdout():
            self.client = VersionedClient(connection_mode=p.DIRECT)
        self._reads: dict = {}
        self._homes: dict[str, list[float]] = {}
        self._build()
        self.camera_jitter = 0.0
        self._jitter_rng = np.random.default_rng(0)

    # -- construction ---------------------------------------------------------------------------
    def _build(self) -> None:
        """(Re)create the world. Every episode rebuilds it from scratch (``resetSimulation``), so
        an episode depends on its seed only, not on what the world simulated before: Bullet's
        solver and contact caches survive ``saveState``/``restoreState``."""
        self._build_world()
        self._build_phantom()
        self._build_objects()
        self._build_arms()

    def _build_world(self) -> None:
        c, cfg = self.client, self.cfg
        c.resetSimulation()
        c.setTimeStep(1.0 / cfg.physics_hz)
        c.setGravity(0, 0, -9.81 * SIM_SCALE)
        c.setPhysicsEngineParameter(numSolverIterations=cfg.solver_iterations, deterministicOverlappingPairs=1)

    def _build_phantom(self) -> None:
        """The pad (a compliant rigid box) and the table."""
        c, cfg, S = self.client, self.cfg, SIM_SCALE
        sx, sy, sz = cfg.phantom_size
        col = c.createCollisionShape(p.GEOM_BOX, halfExtents=[S * sx / 2, S * sy / 2, S * sz / 2])
        vis = c.createVisualShape(p.GEOM_BOX, halfExtents=[S * sx / 2, S * sy / 2, S * sz / 2], rgbaColor=[0.93, 0.62, 0.60, 1])
        self.phantom = c.createMultiBody(0, col, vis, basePosition=[0, 0, S * sz / 2])
        c.changeDynamics(
            self.phantom, -1, contactStiffness=cfg.phantom_stiffness, contactDamping=cfg.phantom_damping,
            lateralFriction=0.8,
        )
        table_col = c.createCollisionShape(p.GEOM_PLANE)
        table_vis = c.createVisualShape(p.GEOM_BOX, halfExtents=[S * 0.8, S * 0.8, 0.001], rgbaColor=[0.35, 0.45, 0.55, 1])
        self.table = c.createMultiBody(0, table_col, table_vis)

    def _build_objects(self) -> None:
        """What the suite manipulates, built between the pad and the arms: nothing here."""

    #: the instrument of each arm (a URDF in ``assets``)
    instruments = {"left": ASSET, "right": ASSET}

    def _build_arms(self) -> None:
        c, cfg, S = self.client, self.cfg, SIM_SCALE
        self.arms = {}
        for side, (x, yaw) in zip(ARMS, ((-cfg.base_offset, 0.0), (cfg.base_offset, math.pi))):
            body = c.loadURDF(
                str(self.instruments[side]), basePosition=[S * x, 0, 0], baseOrientation=c.getQuaternionFromEuler([0, 0, yaw]),
                useFixedBase=True, globalScaling=S, flags=p.URDF_USE_SELF_COLLISION_EXCLUDE_ALL_PARENTS,
            )
            joints, links = {}, {}
            for j in range(c.getNumJoints(body)):
                info = c.getJointInfo(body, j)
                joints[info[1].decode()] = j
                links[info[12].decode()] = j
            arm = {
                "body": body,
                "arm_joints": [joints[n] for n in ARM_JOINTS],
                "jaw_joints": [joints[n] for n in JAW_JOINTS],
                "tcp": links["tcp"],
                "jaws": [links["jaw1"], links["jaw2"]],
                "camera": links["wrist_camera"],
                "lower": [c.getJointInfo(body, joints[n])[8] for n in ARM_JOINTS],
                "upper": [c.getJointInfo(body, joints[n])[9] for n in ARM_JOINTS],
            }
            arm["movable"] = [j for j in range(c.getNumJoints(body)) if c.getJointInfo(body, j)[2] != p.JOINT_FIXED]
            for link in range(-1, c.getNumJoints(body)):
                c.changeDynamics(body, link, linearDamping=0.0, angularDamping=0.0)
            for jaw in arm["jaws"]:
                c.changeDynamics(body, jaw, lateralFriction=1.0)
                # The pad is compliant tissue: closing jaws sink into it rather than being
                # stopped by it (Bullet's stiff contact would block closure at mm scale).
                c.setCollisionFilterPair(body, self.phantom, jaw, -1, 0)
            self.arms[side] = arm
            if side not in self._homes:
                self._homes[side] = self._solve_home(side)
            arm["home"] = self._homes[side]
        self.grasps: dict[str, dict | None] = {side: None for side in ARMS}
        self.targets: dict[str, dict] = {}
        for side in ARMS:
            pos, quat = self.tcp_pose(side)
            self.targets[side] = {"pos": pos, "quat": quat, "jaw": JAW_LIMIT * 0.8}
        self._proj = c.computeProjectionMatrixFOV(
            cfg.fov, cfg.image_size[1] / cfg.image_size[0], 0.01 * S, 2.0 * S
        )

    def _solve_home(self, side: str) -> list[float]:
        """Joint angles with the TCP at ``HOME_TCP[side]``, tool down, jaw axis along y."""
        c, arm = self.client, self.arms[side]
        for j, q in zip(arm["arm_joints"], IK_SEED):
            c.resetJointState(arm["body"], j, q)
        quat = tool_orientation(side, HOME_TCP[side][0], [0.0, -1.0 if side == "left" else 1.0, 0.0])
        goal = (np.array(HOME_TCP[side]) * SIM_SCALE).tolist()
        index = {j: i for i, j in enumerate(arm["movable"])}
        for _ in range(5):
            sol = c.calculateInverseKinematics(
                arm["body"], arm["tcp"], goal, quat.tolist(), lowerLimits=arm["lower"] + [0.0, 0.0],
                upperLimits=arm["upper"] + [JAW_LIMIT, JAW_LIMIT],
                jointRanges=[u - l for l, u in zip(arm["lower"], arm["upper"])] + [JAW_LIMIT] * 2,
                restPoses=list(IK_SEED) + [0.0, 0.0], maxNumIterations=200, residualThreshold=1e-6,
            )
            for j in arm["arm_joints"]:
                c.resetJointState(arm["body"], j, sol[index[j]])
        pos, _ = self.tcp_pose(side)
        if np.linalg.norm(pos - HOME_TCP[side]) > 1e-3:
            raise RuntimeError(f"the {side} arm cannot reach its home pose {HOME_TCP[side]} (got {pos}).")
        return [sol[index[j]] for j in arm["arm_joints"]]

    # -- state ------------------------------------------------------------------------------------
    def reset(self, *, phantom_xy: np.ndarray) -> None:
        """Rebuild the world: arms home with jaws open, the pad at ``phantom_xy``, no grasps
        (a suite's scene then places its objects)."""
        c, S, cfg = self.client, SIM_SCALE, self.cfg
        self._build()
        c.resetBasePositionAndOrientation(self.phantom, [S * phantom_xy[0], S * phantom_xy[1], S * cfg.surface_z / 2], [0, 0, 0, 1])
        for side, arm in self.arms.items():
            for j, q in zip(arm["arm_joints"], arm["home"]):
                c.resetJointState(arm["body"], j, q, 0.0)
            for j in arm["jaw_joints"]:
                c.resetJointState(arm["body"], j, JAW_LIMIT * 0.8, 0.0)
            pos, quat = self.tcp_pose(side)
            self.targets[side] = {"pos": pos, "quat": quat, "jaw": JAW_LIMIT * 0.8}
            self._command(side)

    def shift_phantom(self, dxy: np.ndarray) -> None:
        """Move the pad by ``dxy`` [m] (a disturbance)."""
        c, S = self.client, SIM_SCALE
        pos, quat = c.getBasePositionAndOrientation(self.phantom)
        c.resetBasePositionAndOrientation(self.phantom, [pos[0] + S * dxy[0], pos[1] + S * dxy[1], pos[2]], quat)

    @world_read
    def tcp_pose(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        arm = self.arms[side]
        state = self.client.getLinkState(arm["body"], arm["tcp"], computeForwardKinematics=True)
        return np.array(state[4]) / SIM_SCALE, np.array(state[5])

    @world_read
    def jaw_angles(self, side: str) -> np.ndarray:
        arm = self.arms[side]
        return np.array([s[0] for s in self.client.getJointStates(arm["body"], arm["jaw_joints"])])

    @world_read
    def arm_joints(self, side: str) -> np.ndarray:
        arm = self.arms[side]
        return np.array([s[0] for s in self.client.getJointStates(arm["body"], arm["arm_joints"])])

    @world_read
    def jaw_footprint(self, side: str) -> np.ndarray:
        """``[16, 3]`` world corners of both jaw boxes (true scale)."""
        c, arm = self.client, self.arms[side]
        corners = []
        for jaw in arm["jaws"]:
            shape = c.getCollisionShapeData(arm["body"], jaw)[0]
            half = np.array(shape[3]) / 2.0  # box dimensions (already scaled)
            # the collision frame is given relative to the link's centre-of-mass frame
            st = c.getLinkState(arm["body"], jaw, computeForwardKinematics=True)
            frame_pos, frame_quat = c.multiplyTransforms(st[0], st[1], shape[5], shape[6])
            corners.append(np.array(frame_pos) + (_BOX_SIGNS * half) @ quat_to_matrix(frame_quat).T)
        return np.concatenate(corners) / SIM_SCALE

    def midpoint_in_jaw_projection(self, side: str, point: np.ndarray) -> bool:
        """Whether ``point`` lies inside the projection of the two jaws onto the phantom plane."""
        return convex_hull_contains(self.jaw_footprint(side)[:, :2], point[:2])

    @world_read
    def jaw_contacts(self, side: str) -> tuple[bool, bool]:
        c, arm = self.client, self.arms[side]
        return tuple(
            len(c.getContactPoints(bodyA=arm["body"], bodyB=self.graspable, linkIndexA=jaw)) > 0
            for jaw in arm["jaws"]
        )

    # -- control ----------------------------------------------------------------------------------
    def safety_filter(self, side: str, pos, rotvec, jaw) -> tuple[dict, dict]:
        """Clamp a commanded TCP pose and jaw opening against ``side``'s measured TCP pose and
        previous jaw target (:func:`shape_tcp_command`); return the target and clamp flags."""
        cur_pos, cur_quat = self.tcp_pose(side)
        return shape_tcp_command(self.cfg, pos, rotvec, jaw, cur_pos, cur_quat, self.targets[side]["jaw"])

    def set_target(self, side: str, target: dict, *, tracking_error: np.ndarray | None = None) -> None:
        """Command a (safety-filtered) target. ``tracking_error`` [m] displaces what the motors
        track (actuation noise) without changing the setpoint the robot reports."""
        self.targets[side] = target
        self._command(side, tracking_error)

    def _command(self, side: str, tracking_error: np.ndarray | None = None) -> None:
        t = self.targets[side]
        pos = t["pos"] if tracking_error is None else t["pos"] + tracking_error
        self.command_joints(side, self.solve_ik(side, pos, t["quat"]), [t["jaw"]] * 2)

    def solve_ik(self, side: str, pos, quat) -> list[float]:
        """Arm joint angles [rad] putting ``side``'s TCP at ``pos`` [m] with orientation
        ``quat``, solved from the arm's current joint state with the platform's IK settings
        (the hardware env's :class:`~tdhd_rl.envs.hardware.ArmKinematics` solves with this too)."""
        c, arm = self.client, self.arms[side]
        lower, upper = arm["lower"], arm["upper"]
        solution = c.calculateInverseKinematics(
            arm["body"], arm["tcp"], (np.asarray(pos, dtype=float) * SIM_SCALE).tolist(), np.asarray(quat, dtype=float).tolist(),
            lowerLimits=lower + [0.0, 0.0], upperLimits=upper + [JAW_LIMIT, JAW_LIMIT],
            jointRanges=[u - l for l, u in zip(lower, upper)] + [JAW_LIMIT] * 2,
            restPoses=list(arm["home"]) + [0.0, 0.0], maxNumIterations=self.cfg.ik_iterations, residualThreshold=1e-6,
        )
        index = {j: i for i, j in enumerate(arm["movable"])}
        return [solution[index[j]] for j in arm["arm_joints"]]

    def command_joints(self, side: str, joints, jaws) -> None:
        """Position targets for the six arm joints [rad] and the two jaws [rad] of ``side``,
        tracked by the joint motors from the next physics step (no IK, no filtering: the
        caller's job; the hardware env's :class:`~tdhd_rl.envs.hardware.SimDriver` uses it)."""
        c, arm = self.client, self.arms[side]
        c.setJointMotorControlArray(
            arm["body"], arm["arm_joints"], p.POSITION_CONTROL, targetPositions=[float(v) for v in joints],
            forces=[2000.0] * 6, positionGains=[1.0] * 6,
        )
        c.setJointMotorControlArray(
            arm["body"], arm["jaw_joints"], p.POSITION_CONTROL, targetPositions=[float(v) for v in jaws],
            forces=[200.0] * 2, positionGains=[0.4] * 2,
        )

    def step_physics(self) -> None:
        """One control period: ``cfg.substeps`` physics steps, then the objects' update."""
        for _ in range(self.cfg.substeps):
            self.client.stepSimulation()
        self._update_objects()

    def _update_objects(self) -> None:
        """The suite's grasp model (and whatever else its objects do) after the physics."""

    # -- grasp model ------------------------------------------------------------------------------
    def grasped(self, side: str) -> bool:
        return self.grasps[side] is not None

    def release(self, side: str) -> None:
        g = self.grasps[side]
        if g is not None:
            self.client.removeConstraint(g["cid"])
            for jaw in self.arms[side]["jaws"]:
                self.client.setCollisionFilterPair(self.arms[side]["body"], self.graspable, jaw, -1, 1)
            self.grasps[side] = None

    # -- cameras -----------------------------------------------------------------------------------
    def render(self, camera: str, *, depth: bool = False):
        """``(rgb uint8 [H, W, 3], depth float32 [H, W] in metres or None)`` of one camera."""
        c, cfg, S = self.client, self.cfg, SIM_SCALE
        h, w = cfg.image_size
        if camera == "exterior":
            eye = np.array(cfg.exterior_eye)
            if self.camera_jitter:
                eye = eye + self._jitter_rng.normal(0.0, self.camera_jitter, 3)
            view = c.computeViewMatrix((eye * S).tolist(), (np.array(cfg.exterior_target) * S).tolist(), [0, 0, 1])
        else:
            arm = self.arms["left" if camera == "left_wrist" else "right"]
            st = c.getLinkState(arm["body"], arm["camera"], computeForwardKinematics=True)
            pos, quat = np.array(st[4]), np.array(st[5])
            m = quat_to_matrix(quat)
            # optical frame: view along link +z, image up is link -y (see the URDF header)
            view = c.computeViewMatrix(pos.tolist(), (pos + m[:, 2]).tolist(), (-m[:, 1]).tolist())
        _, _, rgba, zbuf, _ = c.getCameraImage(
            w, h, view, self._proj, renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK,
            shadow=0,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3]
        if not depth:
            return rgb, None
        near, far = 0.01 * S, 2.0 * S
        zbuf = np.asarray(zbuf, dtype=np.float32).reshape(h, w)
        metres = far * near / (far - (far - near) * zbuf) / S
        return rgb, metres.astype(np.float32)

    def close(self) -> None:
        try:
            self.client.disconnect()
        except Exception:  # already disconnected  # noqa: BLE001
            pass


def shape_tcp_command(cfg: SceneConfig, pos, rotvec, jaw, cur_pos, cur_quat, prev_jaw: float) -> tuple[dict, dict]:
    """The Cartesian command limits of the platform, shared by the simulated scene and the
    hardware env: clamp a commanded TCP pose and jaw opening; return the target and flags.

    Order: workspace box on the position; then per-step limits against the *measured* TCP
    pose (translation ``max_speed / control_hz``, rotation ``max_angular_speed /
    control_hz``) and against the previous jaw target; jaw range ``[0, JAW_LIMIT]``.
    """
    dt = 1.0 / cfg.control_hz
    pos = np.asarray(pos, dtype=float)
    flags = {"workspace": False, "velocity": False, "jaw": False}
    low, high = np.array(cfg.workspace_low), np.array(cfg.workspace_high)
    boxed = np.clip(pos, low, high)
    flags["workspace"] = bool((boxed != pos).any())
    delta = boxed - cur_pos
    step = np.linalg.norm(delta)
    limit = cfg.max_speed * dt
    if step > limit:
        boxed = cur_pos + delta * (limit / step)
        flags["velocity"] = True
    quat, rot_clamped = limit_rotation(cur_quat, tool_quat(rotvec), cfg.max_angular_speed * dt)
    flags["velocity"] |= rot_clamped
    jaw_c = float(np.clip(jaw, 0.0, JAW_LIMIT))
    jaw_rate = float(np.clip(jaw_c, prev_jaw - cfg.max_jaw_speed * dt, prev_jaw + cfg.max_jaw_speed * dt))
    flags["jaw"] = jaw_rate != float(jaw)
    return {"pos": boxed, "quat": quat, "jaw": jaw_rate}, flags
