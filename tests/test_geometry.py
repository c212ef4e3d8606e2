"""The scalar-math rigid-body helpers against the textbook numpy formulas they replace."""
from __future__ import annotations

import numpy as np
import pytest

from tdhd_rl.envs import geometry as G


def reference_matrix(q):
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def reference_mul(a, b):
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def reference_rotvec(q):
    q = np.asarray(q, dtype=float) / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    s = np.linalg.norm(q[:3])
    if s < 1e-12:
        return 2.0 * q[:3]
    return q[:3] / s * 2.0 * np.arctan2(s, q[3])


@pytest.mark.parametrize("seed", range(5))
def test_helpers_match_the_numpy_formulas(seed):
    rng = np.random.default_rng(seed)
    for _ in range(200):
        a, b = rng.normal(size=4) * rng.uniform(0.1, 3.0), rng.normal(size=4)
        v = rng.normal(size=3)
        np.testing.assert_allclose(G.quat_to_matrix(a), reference_matrix(a), rtol=0, atol=1e-14)
        np.testing.assert_allclose(G.quat_rotate(a, v), reference_matrix(a) @ v, rtol=0, atol=1e-13)
        np.testing.assert_allclose(G.quat_mul(a, b), reference_mul(a, b), rtol=0, atol=1e-14)
        np.testing.assert_allclose(G.rotvec_from_quat(a), reference_rotvec(a), rtol=0, atol=1e-13)


def test_helpers_accept_lists_and_float32_and_return_float64_arrays():
    q32 = np.array([0.1, -0.2, 0.3, 0.9], dtype=np.float32)
    for out in (G.quat_rotate(q32, [1, 0, 0]), G.quat_mul(q32, [0, 0, 0, 1]), G.rotvec_from_quat(list(q32)),
                G.quat_to_matrix(q32)):
        assert isinstance(out, np.ndarray) and out.dtype == np.float64
    np.testing.assert_allclose(G.rotvec_from_quat([0, 0, 0, 1]), np.zeros(3))
    np.testing.assert_allclose(G.rotvec_from_quat([0, 0, 0, -1]), np.zeros(3))  # shortest: identity


def test_rotvec_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(100):
        r = rng.normal(size=3)
        r *= rng.uniform(0, np.pi - 1e-3) / np.linalg.norm(r)
        np.testing.assert_allclose(G.rotvec_from_quat(G.quat_from_rotvec(r)), r, atol=1e-12)


def test_convex_hull_contains():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5], [1, 1]], dtype=float)  # interior + duplicate
    assert G.convex_hull_contains(square, np.array([0.5, 0.2]))
    assert G.convex_hull_contains(square, [0.999, 0.999])
    assert not G.convex_hull_contains(square, [1.01, 0.5])
    assert G.convex_hull_contains(square, [1.01, 0.5], tol=0.02)
    assert not G.convex_hull_contains(np.array([[0, 0], [1, 1], [2, 2]]), [1, 1])  # degenerate: a segment
    assert not G.convex_hull_contains(np.zeros((2, 2)), [0, 0])
    rng = np.random.default_rng(0)
    for _ in range(200):  # against the half-plane test of a known convex polygon (a rotated box)
        c, s = np.cos(a := rng.uniform(0, np.pi)), np.sin(a)
        box = np.array([[-1, -0.3], [1, -0.3], [1, 0.3], [-1, 0.3]]) @ np.array([[c, s], [-s, c]])
        q = rng.uniform(-1.2, 1.2, 2)
        local = q @ np.array([[c, s], [-s, c]]).T
        inside = abs(local[0]) < 1 and abs(local[1]) < 0.3
        if min(1 - abs(local[0]), 0.3 - abs(local[1])) ** 2 > 1e-12:  # not on the boundary
            assert G.convex_hull_contains(np.concatenate([box, box * 0.5]), q) == inside
