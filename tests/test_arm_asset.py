"""The RM65 + surgical instrument URDF: structure, and PyBullet IK over the surgical workspace.

Scene layout reproduced here (the simulation runs at 5x scale for contact stability, so the
URDF is loaded with ``globalScaling=5`` and every position is multiplied by 5):
left arm base at (-0.40, 0, 0) with yaw 0 (facing +x), right arm base at (+0.40, 0, 0) with
yaw pi (facing -x).

IK domain validated (true scale; ``u`` = target coordinate along the arm's facing direction,
u = x for the left arm, u = -x for the right arm):

* TCP position uniform in the box x, y in [-0.10, 0.10], z in [0.03, 0.18] m;
* tool axis (tcp z) pointing down, tilted toward the arm's facing direction (jaw tips leaning
  toward the opposite arm, the shaft coming in from the arm's own side) by
  ``beta = 20 deg + 10 deg * u / 0.10 m`` (10 deg at the near edge, 30 deg at the far edge),
  plus a random extra tilt of up to 5 deg in any direction, so 5 to 35 deg from world -z;
* yaw about world z uniform over the full range [-pi, pi] (joint6 has +-360 deg, so yaw is
  never the limit).

Why the tilt is not "vertical +- 30 deg in any direction": the wrist centre sits 0.359 m behind
the TCP (d6 = 0.144 + 0.215 of instrument) and the arm reaches 0.466 m from the shoulder, so
from a base 0.40 m away a vertical tool cannot reach the far half of the box (x > ~0 for the
left arm), while a tool tilted 30 deg toward the far side folds the elbow past its 135 deg
limit at the near, low edge. Only a position-dependent inward tilt covers the whole box.

Tolerances: TCP position error < 1 mm and orientation error < 2 deg (true scale) after up to
``IK_ROUNDS`` rounds of ``calculateInverseKinematics`` (200 iterations, residual 1e-5), each
round started from the previous solution, the first from ``HOME_JOINTS``.
"""

from __future__ import annotations

import ctypes
import math
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
from pybullet_utils import bullet_client

URDF = Path(__file__).resolve().parents[1] / "tdhd_rl" / "envs" / "assets" / "rm65_instrument.urdf"
SCALE = 5.0

# Tool 20 deg from vertical, tilted toward the arm's facing direction, TCP over the workspace
# centre (0, 0, 0.105) m, elbow up, q4 = 0; q6 = -pi/2 puts the jaw opening (tcp x) along
# world -y for the left arm (+y for the right arm) and the wrist camera image upright (its up
# vector, link -y, points forward/up). Same values for both arms (the right arm is the left
# one rotated by pi about world z).
HOME_JOINTS = (0.0, 0.2845, 1.4967, 0.0, 1.0113, -1.5708)
HOME_TCP = (0.0, 0.0, 0.105)
HOME_TILT_DEG = 20.0

# name: ((x, y, z) base position at true scale, base yaw, facing sign along world x)
ARMS = {"left": ((-0.40, 0.0, 0.0), 0.0, 1.0), "right": ((0.40, 0.0, 0.0), math.pi, -1.0)}

WORKSPACE_LO = np.array([-0.10, -0.10, 0.03])
WORKSPACE_HI = np.array([0.10, 0.10, 0.18])
TILT_CENTRE_DEG, TILT_SLOPE_DEG, TILT_JITTER_DEG = 20.0, 10.0, 5.0
N_TARGETS = 30
IK_ROUNDS = 5
POS_TOL = 1e-3  # m, true scale
ORN_TOL_DEG = 2.0

ARM_JOINTS = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
ARM_LIMITS_DEG = (178.0, 130.0, 135.0, 178.0, 128.0, 360.0)
JAW_JOINTS = ("jaw1_joint", "jaw2_joint")
JAW_LIMITS = (0.0, 0.7)
# PyBullet joint index (= child link index) of every joint, as the scene may hard-code them.
JOINT_INDEX = {
    "joint1": 0, "joint2": 1, "joint3": 2, "joint4": 3, "joint5": 4, "joint6": 5,
    "shaft_joint": 6, "wrist_joint": 7, "jaw1_joint": 8, "jaw2_joint": 9,
    "tcp_joint": 10, "wrist_camera_joint": 11,
}
LINK_INDEX = {
    "link1": 0, "link2": 1, "link3": 2, "link4": 3, "link5": 4, "link6": 5,
    "shaft": 6, "wrist": 7, "jaw1": 8, "jaw2": 9, "tcp": 10, "wrist_camera": 11,
}
TCP = LINK_INDEX["tcp"]


def _rot(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    norm = np.linalg.norm(axis)
    if norm < 1e-12:
        return np.eye(3)
    k = axis / norm
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * kx @ kx


def _quat(r: np.ndarray) -> list[float]:
    """Rotation matrix -> PyBullet quaternion (x, y, z, w), Shepperd's method."""
    tr = np.trace(r)
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = [s / 4, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s]
    elif r[1, 1] > r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
        q = [(r[0, 1] + r[1, 0]) / s, s / 4, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
        q = [(r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, s / 4, (r[1, 0] - r[0, 1]) / s]
    return q


def _pose(client, body: int, link: int) -> tuple[np.ndarray, np.ndarray]:
    state = client.getLinkState(body, link, computeForwardKinematics=True)
    return np.array(state[4]), np.array(client.getMatrixFromQuaternion(state[5])).reshape(3, 3)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(a.T @ b) - 1.0) / 2.0, -1.0, 1.0)))


def _load(client, name: str) -> int:
    (x, y, z), yaw, _ = ARMS[name]
    return client.loadURDF(
        str(URDF), [x * SCALE, y * SCALE, z * SCALE], client.getQuaternionFromEuler([0, 0, yaw]),
        useFixedBase=True, globalScaling=SCALE,
    )


@pytest.fixture(scope="module")
def scene():
    client = bullet_client.BulletClient(connection_mode=p.DIRECT)
    arms = {name: _load(client, name) for name in ARMS}
    yield client, arms
    client.disconnect()


def _movable(client, body: int) -> list[int]:
    return [j for j in range(client.getNumJoints(body)) if client.getJointInfo(body, j)[2] != p.JOINT_FIXED]


def _set(client, body: int, joints, values) -> None:
    for j, q in zip(joints, values):
        client.resetJointState(body, j, q)


def _sample_target(rng: np.random.Generator, facing: float) -> tuple[np.ndarray, np.ndarray]:
    pos = rng.uniform(WORKSPACE_LO, WORKSPACE_HI)
    beta = math.radians(TILT_CENTRE_DEG + TILT_SLOPE_DEG * facing * pos[0] / 0.10)
    nominal = np.array([facing * math.sin(beta), 0.0, -math.cos(beta)])
    e1 = np.cross(nominal, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(nominal, e1)
    jitter = math.radians(TILT_JITTER_DEG) * math.sqrt(rng.uniform())
    azimuth = rng.uniform(-math.pi, math.pi)
    axis = math.cos(jitter) * nominal + math.sin(jitter) * (math.cos(azimuth) * e1 + math.sin(azimuth) * e2)
    yaw = rng.uniform(-math.pi, math.pi)
    down = np.diag([1.0, -1.0, -1.0])  # tcp z = world -z, tcp x = world x
    tilt = _rot(np.cross([0.0, 0.0, -1.0], axis), math.acos(np.clip(-axis[2], -1.0, 1.0)))
    return pos, tilt @ _rot([0.0, 0.0, 1.0], yaw) @ down


def test_loads_without_warnings(capfd):
    client = bullet_client.BulletClient(connection_mode=p.DIRECT)
    try:
        body = client.loadURDF(str(URDF), useFixedBase=True)
        assert body >= 0
        ctypes.CDLL(None).fflush(None)  # PyBullet warns through C stdio
        out = capfd.readouterr()
    finally:
        client.disconnect()
    text = (out.out + out.err).lower()
    assert "warn" not in text and "error" not in text, text


def test_names_types_and_limits(scene):
    client, arms = scene
    for body in arms.values():
        assert client.getBodyInfo(body)[0].decode() == "base"
        info = {client.getJointInfo(body, j)[1].decode(): client.getJointInfo(body, j)
                for j in range(client.getNumJoints(body))}
        assert {n: i[0] for n, i in info.items()} == JOINT_INDEX
        assert {i[12].decode(): i[0] for i in info.values()} == LINK_INDEX
        movable = [client.getJointInfo(body, j)[1].decode() for j in _movable(client, body)]
        assert movable == list(ARM_JOINTS + JAW_JOINTS)
        for name, lim in zip(ARM_JOINTS, ARM_LIMITS_DEG):
            i = info[name]
            assert i[2] == p.JOINT_REVOLUTE
            assert i[8] == pytest.approx(-math.radians(lim), abs=1e-5)
            assert i[9] == pytest.approx(math.radians(lim), abs=1e-5)
            assert i[10] == pytest.approx(60.0) and i[11] == pytest.approx(3.0)
        for name, sign in zip(JAW_JOINTS, (1.0, -1.0)):
            i = info[name]
            assert i[2] == p.JOINT_REVOLUTE and i[16] == LINK_INDEX["wrist"]
            assert (i[8], i[9]) == pytest.approx(JAW_LIMITS)
            assert (i[10], i[11]) == pytest.approx((2.0, 4.0))
            assert i[13] == pytest.approx((0.0, sign, 0.0))
        assert info["tcp_joint"][16] == LINK_INDEX["wrist"]
        assert info["wrist_camera_joint"][16] == LINK_INDEX["shaft"]


def test_home_pose_and_tool_frames(scene):
    client, arms = scene
    for name, body in arms.items():
        facing = ARMS[name][2]
        joints = _movable(client, body)
        _set(client, body, joints, list(HOME_JOINTS) + [0.0, 0.0])
        pos, rot = _pose(client, body, TCP)
        assert np.linalg.norm(pos / SCALE - HOME_TCP) < 1e-3
        tilt = np.array([facing * math.sin(math.radians(HOME_TILT_DEG)), 0.0, -math.cos(math.radians(HOME_TILT_DEG))])
        assert math.degrees(math.acos(np.clip(rot[:, 2] @ tilt, -1, 1))) < 0.5
        elbow, _ = _pose(client, body, LINK_INDEX["link3"])
        wrist_centre, _ = _pose(client, body, LINK_INDEX["link5"])
        assert elbow[2] > wrist_centre[2]  # elbow up
        # wrist camera: z looks at the jaws (within 12 deg of the tcp), x parallel to tcp x
        cam_pos, cam_rot = _pose(client, body, LINK_INDEX["wrist_camera"])
        to_tcp = (pos - cam_pos) / np.linalg.norm(pos - cam_pos)
        assert cam_rot[:, 2] @ to_tcp > math.cos(math.radians(12.0))
        assert cam_rot[:, 0] @ rot[:, 0] > 1 - 1e-9
        assert np.linalg.norm((pos - cam_pos) / SCALE) == pytest.approx(math.hypot(0.025, 0.02), abs=1e-6)
        # jaws: closed at 0 (inner faces on the tool-axis plane), jaw1 opens to +x, jaw2 to -x
        for angle in (0.0, 0.5):
            _set(client, body, joints[6:], [angle, angle])
            tcp_pos, tcp_rot = _pose(client, body, TCP)
            for link, sign in ((LINK_INDEX["jaw1"], 1.0), (LINK_INDEX["jaw2"], -1.0)):
                com = np.array(client.getLinkState(body, link, computeForwardKinematics=True)[0])
                local = tcp_rot.T @ (com - tcp_pos) / SCALE
                expected_x = 0.00075 * math.cos(angle) + 0.005 * math.sin(angle)
                assert local[0] == pytest.approx(sign * expected_x, abs=1e-6)
                assert abs(local[1]) < 1e-6
        _set(client, body, joints[6:], [0.0, 0.0])


@pytest.mark.parametrize("arm", list(ARMS))
def test_ik_reaches_surgical_workspace(scene, arm):
    client, arms = scene
    body, facing = arms[arm], ARMS[arm][2]
    joints = _movable(client, body)
    info = [client.getJointInfo(body, j) for j in joints]
    lower = [i[8] for i in info]
    upper = [i[9] for i in info]
    ranges = [u - lo for lo, u in zip(lower, upper)]
    rest = list(HOME_JOINTS) + [0.0, 0.0]
    rng = np.random.default_rng(20240 + int(facing > 0))
    for _ in range(N_TARGETS):
        target_pos, target_rot = _sample_target(rng, facing)
        target_quat = _quat(target_rot)
        assert np.allclose(np.array(client.getMatrixFromQuaternion(target_quat)).reshape(3, 3), target_rot, atol=1e-9)
        sim_pos = list(target_pos * SCALE)
        _set(client, body, joints, rest)
        for _round in range(IK_ROUNDS):
            solution = client.calculateInverseKinematics(
                body, TCP, sim_pos, target_quat, lowerLimits=lower, upperLimits=upper,
                jointRanges=ranges, restPoses=rest, maxNumIterations=200, residualThreshold=1e-5,
            )
            _set(client, body, joints, solution)
            pos, rot = _pose(client, body, TCP)
            pos_err = np.linalg.norm(pos / SCALE - target_pos)
            orn_err = _angle_deg(rot, target_rot)
            if pos_err < POS_TOL and orn_err < ORN_TOL_DEG:
                break
        assert pos_err < POS_TOL, (arm, target_pos, pos_err)
        assert orn_err < ORN_TOL_DEG, (arm, target_pos, orn_err)
        q = np.array(solution)
        assert np.all(q >= np.array(lower) - 1e-6) and np.all(q <= np.array(upper) + 1e-6)
    _set(client, body, joints, rest)
