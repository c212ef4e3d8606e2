"""Small rigid-body helpers on numpy arrays (quaternions are ``[x, y, z, w]``, as in PyBullet).

The env calls these thousands of times per episode on 3- and 4-vectors, where numpy's per-call
overhead is most of the cost: the hot ones (:func:`quat_mul`, :func:`quat_to_matrix`,
:func:`quat_rotate`, :func:`rotvec_from_quat`) work on Python floats and return arrays.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = [
    "TOOL_DOWN",
    "convex_hull_contains",
    "quat_from_matrix",
    "quat_from_rotvec",
    "quat_mul",
    "quat_conj",
    "quat_rotate",
    "quat_to_matrix",
    "rotvec_from_quat",
    "tool_rotvec",
    "tool_quat",
    "limit_rotation",
]


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = (float(v) for v in a)
    bx, by, bz, bw = (float(v) for v in b)
    return np.array([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([-q[0], -q[1], -q[2], q[3]])


def _unit(q) -> tuple[float, float, float, float]:
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return x / n, y / n, z / n, w / n


def _matrix_rows(q) -> tuple[tuple[float, ...], ...]:
    x, y, z, w = _unit(q)
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    return np.array(_matrix_rows(q))


def quat_from_matrix(m: np.ndarray) -> np.ndarray:
    t = np.trace(m)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    return q / np.linalg.norm(q)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    (a, b, c), (d, e, f), (g, h, i) = _matrix_rows(q)
    x, y, z = (float(t) for t in v)
    return np.array([a * x + b * y + c * z, d * x + e * y + f * z, g * x + h * y + i * z])


def quat_from_rotvec(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, dtype=float)
    angle = np.linalg.norm(r)
    if angle < 1e-12:
        return np.array([0.5 * r[0], 0.5 * r[1], 0.5 * r[2], 1.0]) / np.sqrt(1 + 0.25 * angle**2)
    axis = r / angle
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])


def rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = _unit(q)
    if w < 0:  # shortest rotation: angle in [0, pi]
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        return np.array([2.0 * x, 2.0 * y, 2.0 * z])
    k = 2.0 * math.atan2(s, w) / s
    return np.array([x * k, y * k, z * k])


#: Reference orientation of an instrument pointing straight down (tool z = world -z, tool x =
#: world +x). Orientations in actions and observations are rotation vectors *relative to it*,
#: so the nominal pose is near zero instead of at the rotation-vector singularity (angle pi).
TOOL_DOWN = np.array([1.0, 0.0, 0.0, 0.0])  # 180 degrees about world x


def tool_quat(rotvec: np.ndarray) -> np.ndarray:
    """World orientation of the tool from its rotation vector relative to :data:`TOOL_DOWN`."""
    return quat_mul(quat_from_rotvec(rotvec), TOOL_DOWN)


def tool_rotvec(quat: np.ndarray) -> np.ndarray:
    """Rotation vector relative to :data:`TOOL_DOWN` of a world tool orientation."""
    return rotvec_from_quat(quat_mul(quat, quat_conj(TOOL_DOWN)))


def limit_rotation(current: np.ndarray, target: np.ndarray, max_angle: float) -> tuple[np.ndarray, bool]:
    """Rotate from ``current`` toward ``target`` (quaternions) by at most ``max_angle`` rad."""
    rel = rotvec_from_quat(quat_mul(target, quat_conj(current)))
    angle = np.linalg.norm(rel)
    if angle <= max_angle:
        return target, False
    return quat_mul(quat_from_rotvec(rel * (max_angle / angle)), current), True


def convex_hull_contains(points: np.ndarray, query: np.ndarray, tol: float = 0.0) -> bool:
    """Whether the 2-D ``query`` lies inside the convex hull of ``points`` ``[N, 2]``."""
    # Andrew's monotone chain on Python floats (a few dozen points: numpy per-element access
    # would cost more than the whole hull)
    pts = sorted(set(map(tuple, np.round(np.asarray(points, dtype=float), 12).tolist())))
    if len(pts) < 3:
        return False

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    hull = lower[:-1] + upper[:-1]
    if len(hull) < 3:
        return False
    q = (float(query[0]), float(query[1]))
    for i, a in enumerate(hull):
        b = hull[(i + 1) % len(hull)]
        # inside = left of every counter-clockwise edge (within tol, in length units)
        if cross(a, b, q) < -tol * math.hypot(b[0] - a[0], b[1] - a[1]):
            return False
    return True
