"""The scene's memoized reads: served from memory until the world changes, never stale."""
from __future__ import annotations

import numpy as np

from tdhd_rl.envs.needle_scene import NeedleConfig, NeedleScene


def test_reads_are_memoized_until_a_call_changes_the_world():
    scene = NeedleScene(NeedleConfig(image_size=(8, 8)))
    try:
        scene.reset(needle_xy=np.zeros(2), needle_yaw=0.0, phantom_xy=np.zeros(2))
        c = scene.client
        v = c.version
        pos, quat = scene.tcp_pose("left")
        c.getLinkState(scene.arms["left"]["body"], scene.arms["left"]["tcp"])  # a read: no new version
        c.getQuaternionFromEuler([0, 0, 0])
        assert c.version == v
        calls = []
        real = c.getLinkState
        c.__dict__["getLinkState"] = lambda *a, **k: calls.append(a) or real(*a, **k)
        again, _ = scene.tcp_pose("left")
        assert not calls and np.array_equal(again, pos)  # from memory
        again[:] = 0.0  # callers get copies: the memo is not changed through them
        assert np.array_equal(scene.tcp_pose("left")[0], pos)

        # a joint motion is a change of the world: the next read reaches Bullet and sees it
        scene.command_joints("left", np.array(scene.arms["left"]["home"]) + 0.05, [0.3, 0.3])
        scene.step_physics()
        assert c.version > v
        moved, _ = scene.tcp_pose("left")
        assert calls and np.linalg.norm(moved - pos) > 1e-4

        # reset*, the needle's placement: the same
        p0 = scene.needle_point(0.0)[0]
        scene.place_needle(np.array([0.02, 0.01]), 0.5)
        assert np.linalg.norm(scene.needle_point(0.0)[0] - p0) > 0.01
        np.testing.assert_allclose(scene.needle_point(0.0)[0][:2], [0.02, 0.01], atol=1e-9)
    finally:
        scene.close()
