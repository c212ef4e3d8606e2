"""The RealMan backend end to end: RealMan's own SDK (``Robotic_Arm``, its C library included)
against the loopback controller emulator, backed by the simulated arms."""
import json
import logging
import math
import os
import socket
import sys
import time

import numpy as np
import pybullet as p
import pytest

from tdhd_rl.envs.hardware.driver import (
    ARMS,
    ConnectionLost,
    DriverError,
    DriverTimeout,
)
from tdhd_rl.envs.hardware.emulator import (
    ERR_JOINT_LIMIT,
    DualRealManEmulator,
    RealManEmulator,
    quat_to_euler_xyz,
)
from tdhd_rl.envs.hardware.realman import (
    GRIPPER_MAX,
    GRIPPER_MIN,
    RealManDriver,
    gripper_to_jaw,
    jaw_to_gripper,
)
from tdhd_rl.envs.hardware.sim import SimArms
from tdhd_rl.envs.platform import JAW_LIMIT

QUANTUM = math.radians(0.001)  # the protocol's joint resolution (0.001 deg)
JAW_QUANTUM = JAW_LIMIT / (GRIPPER_MAX - GRIPPER_MIN)


@pytest.fixture(scope="module")
def sim():
    return SimArms()


@pytest.fixture(scope="module")
def home(sim):
    return {side: (sim.read(side).joints.copy(), 0.2) for side in ARMS}


@pytest.fixture(autouse=True)
def reset_arms(sim, home):
    """Every test starts from the same joints, jaws 0.2 rad, no motion."""
    scene = sim.scene
    for side in ARMS:
        arm, (q, jaw) = scene.arms[side], home[side]
        for j, v in zip(arm["arm_joints"], q):
            scene.client.resetJointState(arm["body"], j, float(v), 0.0)
        for j in arm["jaw_joints"]:
            scene.client.resetJointState(arm["body"], j, jaw, 0.0)
        sim.command(side, q, [jaw, jaw])
    yield


@pytest.fixture
def sdk():
    return pytest.importorskip("Robotic_Arm.rm_robot_interface")


@pytest.fixture
def emu(sim):
    emulator = DualRealManEmulator(sim, realtime=False).start()
    yield emulator
    emulator.stop()


@pytest.fixture
def make_driver(sdk, emu):
    drivers = []

    def make(**kwargs):
        addresses = kwargs.pop("addresses", None) or emu.addresses()
        driver = RealManDriver(**addresses, **kwargs)
        drivers.append(driver)
        return driver

    yield make
    for driver in drivers:
        driver.disconnect()


@pytest.fixture
def driver(make_driver):
    d = make_driver()
    d.connect()
    return d


def steps(sim, n):
    for _ in range(n):
        sim.step()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_resources() -> tuple[int, int]:
    """(threads, open file descriptors) of this process, C threads included."""
    return len(os.listdir("/proc/self/task")), len(os.listdir("/proc/self/fd"))


HANDSHAKE = (
    "get_arm_software_info", "get_arm_current_trajectory", "get_realtime_push", "get_current_work_frame",
    "get_current_tool_frame", "get_install_pose", "get_joint_min_pos", "get_joint_max_pos", "get_joint_max_acc",
    "get_joint_max_speed", "get_DH_data",
)


# -- the SDK itself against the emulator -------------------------------------------------------------
def test_sdk_handshake_and_state(sdk, emu, sim):
    from tdhd_rl.envs.hardware.realman import load_sdk

    load_sdk()
    arm = sdk.RoboticArm()
    handle = arm.rm_create_robot_arm(*emu.addresses()["left"], level=3)
    try:
        assert handle.id != -1
        assert arm.arm_dof == 6
        ret, info = arm.rm_get_robot_info()
        assert ret == 0 and info["arm_dof"] == 6 and info["robot_controller_version"] == 3
        counts = emu["left"].counts
        assert all(counts[c] == 1 for c in HANDSHAKE), dict(counts)
        assert counts["unknown"] == 0 and counts["malformed"] == 0
        ret, state = arm.rm_get_current_arm_state()
        assert ret == 0
        np.testing.assert_allclose(np.radians(state["joint"]), sim.read("left").joints, atol=QUANTUM)
        assert state["err"]["err"] == ["0"]
        # joint limits as the SDK parsed them from the handshake (deg)
        ret, lower = arm.rm_get_joint_min_pos()
        assert ret == 0
        np.testing.assert_allclose(np.radians(lower[:6]), sim.scene.arms["left"]["lower"], atol=QUANTUM)
    finally:
        assert arm.rm_delete_robot_arm() == 0


def test_connect(driver, emu):
    assert driver.connected
    for side in ARMS:
        assert driver._arms[side].arm_dof == 6
        counts = emu[side].counts
        assert all(counts[c] == 1 for c in HANDSHAKE), dict(counts)
        assert counts["unknown"] == 0
    driver.connect()  # already connected: nothing happens
    assert emu["left"].counts["get_arm_software_info"] == 1


def test_read_state_matches_sim(make_driver, sim, emu):
    ticks = iter(range(100, 1000))
    driver = make_driver(clock=lambda: float(next(ticks)))
    driver.connect()
    steps(sim, 3)
    state = driver.read_state()
    for side in ARMS:
        arm = state.arms[side]
        measured = sim.read(side)
        np.testing.assert_allclose(arm.joints, measured.joints, atol=QUANTUM)
        np.testing.assert_allclose(arm.instrument, [measured.instrument.mean()] * 2, atol=JAW_QUANTUM)
        assert arm.error == 0
        # TCP pose in the arm's base frame: position [m] and fixed-axis xyz Euler angles [rad]
        pos, euler = emu[side].tcp_pose_base()
        np.testing.assert_allclose(driver.last_pose[side][:3], pos, atol=2e-6)
        np.testing.assert_allclose(driver.last_pose[side][3:], euler, atol=1e-3)
    assert state.arms["left"].host_time < state.arms["right"].host_time
    assert state.host_time == state.arms["left"].host_time
    assert state.joints().shape == (2, 6) and state.instrument().shape == (2, 2)


def test_following_commands_move_the_arm(driver, sim, emu):
    start = driver.read_state().joints()
    target = start + np.array([0.15, -0.1, 0.1, 0.2, -0.1, 0.3])
    driver.send_targets(target, np.full((2, 2), 0.2))
    time.sleep(0.05)  # movej_canfd has no reply: let the emulator take it
    for i, side in enumerate(ARMS):
        np.testing.assert_allclose(sim.target(side)[0], target[i], atol=1.1 * QUANTUM)
        assert emu[side].counts["movej_canfd"] == 1
    steps(sim, 30)
    reached = driver.read_state().joints()
    assert np.abs(reached - target).max() < 0.02
    assert np.abs(reached - start).max() > 0.1


def test_stop_holds(driver, sim, emu):
    start = driver.read_state().joints()
    driver.send_targets(start + 0.4, np.full((2, 2), 0.2))
    time.sleep(0.05)
    steps(sim, 2)
    driver.stop()
    held = {side: sim.read(side).joints for side in ARMS}
    for side in ARMS:
        assert emu[side].counts["set_arm_stop"] == 1
        np.testing.assert_allclose(sim.target(side)[0], held[side], atol=1e-9)
    steps(sim, 20)
    after = driver.read_state().joints()
    moved_before_stop = np.abs(np.stack([held[s] for s in ARMS]) - start).max()
    assert moved_before_stop > 0.01
    assert np.abs(after - start - 0.4).max() > 0.1  # the slow joints never reached the old target
    assert np.abs(after - np.stack([held[s] for s in ARMS])).max() < 0.05


def test_dropped_reply_times_out_then_recovers(make_driver, emu):
    driver = make_driver(retries=0)
    driver.connect()
    emu["left"].drop_next(1)
    t0 = time.monotonic()
    with pytest.raises(DriverTimeout) as info:
        driver.read_state()
    assert time.monotonic() - t0 < 1.0  # the 100 ms SDK timeout, not the connect timeout
    assert info.value.code == -2 and info.value.arm == "left"
    assert "left" in str(info.value) and "-2" in str(info.value)
    assert driver.read_state().arms["left"].error == 0  # the next call is answered


def test_dropped_reply_is_retried(make_driver, emu):
    driver = make_driver(retries=1)
    driver.connect()
    before = emu["right"].counts["get_current_arm_state"]
    emu["right"].drop_next(1)
    driver.read_state()
    assert emu["right"].counts["get_current_arm_state"] == before + 2
    emu["right"].drop_next(2)
    with pytest.raises(DriverTimeout):
        driver.read_state()


def test_late_reply_is_not_taken_for_the_next_call(make_driver, emu, sim):
    driver = make_driver(retries=0)
    driver.connect()
    old = driver.read_state().joints()
    emu["left"].reply_delay = 0.15  # longer than the 100 ms SDK timeout
    with pytest.raises(DriverTimeout):
        driver.read_state()
    emu["left"].reply_delay = 0.0
    driver.send_targets(old + 0.2, np.full((2, 2), 0.2))
    time.sleep(0.05)
    steps(sim, 30)
    time.sleep(0.2)  # the late reply has arrived by now
    fresh = driver.read_state().joints()
    np.testing.assert_allclose(fresh[0], sim.read("left").joints, atol=QUANTUM)
    assert np.abs(fresh[0] - old[0]).max() > 0.1


def test_connection_drop_and_reconnect(driver, emu, sim):
    driver.read_state()
    assert emu["left"].client_count == 1
    assert emu["left"].disconnect_clients() == 1
    emu["right"].disconnect_clients()
    with pytest.raises((ConnectionLost, DriverTimeout)) as info:
        driver.read_state()
    assert info.value.arm == "left"
    with pytest.raises(ConnectionLost):  # once the SDK has seen the close: -1, send failed
        driver.read_state()
    driver.stop()  # never raises, even on a dead link
    driver.reconnect()
    np.testing.assert_allclose(driver.read_state().joints()[0], sim.read("left").joints, atol=QUANTUM)


def test_reconnect_after_controller_restart(driver, emu, sim):
    ports = emu.ports
    emu.stop()
    with pytest.raises((ConnectionLost, DriverTimeout)):
        driver.read_state()
    with pytest.raises(ConnectionLost):  # controller still off: connect fails, names the arm
        driver.reconnect()
    assert not driver.connected
    emu.start()
    assert emu.ports == ports  # same ports again
    driver.reconnect()
    assert driver.connected
    driver.send_targets(driver.read_state().joints(), np.full((2, 2), 0.3))


@pytest.mark.slow
def test_repeated_controller_restarts(driver, emu, sim):
    """The SDK's multi-thread modes end their receive thread for good when its ``select`` fails
    (a handle deleted while the thread builds its descriptor set); a controller restart with a
    reconnect did that after 1 to 51 cycles (six runs), and afterwards no call of the
    process got a reply. 100 cycles: about 25 s."""
    for cycle in range(100):
        emu.stop()
        with pytest.raises((ConnectionLost, DriverTimeout)):
            driver.read_state()
        with pytest.raises(ConnectionLost):
            driver.reconnect()
        emu.start()
        driver.reconnect()  # raised ConnectionLost ("no reply within ...") once the thread had ended
        assert driver.read_state().joints().shape == (2, 6), cycle


def test_joint_limit_rejection(driver, sim, emu):
    q = driver.read_state().joints()
    before = sim.target("left")[0].copy()
    bad = q.copy()
    bad[0, 0] = sim.scene.arms["left"]["upper"][0] + math.radians(1.0)
    driver.send_targets(bad, np.full((2, 2), 0.2))
    time.sleep(0.05)
    assert emu["left"].counts["rejected"] == 1 and emu["right"].counts["rejected"] == 0
    np.testing.assert_array_equal(sim.target("left")[0], before)  # ignored
    state = driver.read_state()
    assert state.arms["left"].error == ERR_JOINT_LIMIT and state.arms["right"].error == 0
    driver.clear_error()
    assert driver.read_state().arms["left"].error == 0
    # at the limit exactly is accepted
    edge = q.copy()
    edge[0, 0] = sim.scene.arms["left"]["upper"][0]
    driver.send_targets(edge, np.full((2, 2), 0.2))
    time.sleep(0.05)
    assert emu["left"].counts["rejected"] == 1
    assert sim.target("left")[0][0] == pytest.approx(edge[0, 0], abs=QUANTUM)


def test_gripper_round_trip(driver, sim, emu):
    q = driver.read_state().joints()
    jaws = np.array([[0.5, 0.5], [0.1, 0.1]])
    driver.send_targets(q, jaws)
    for i, side in enumerate(ARMS):
        np.testing.assert_allclose(sim.target(side)[1], jaws[i], atol=JAW_QUANTUM)
        assert emu[side].counts["set_gripper_position"] == 1
    steps(sim, 60)
    state = driver.read_state()
    for i, side in enumerate(ARMS):
        measured = sim.read(side).instrument.mean()
        assert measured == pytest.approx(jaws[i, 0], abs=0.02)
        np.testing.assert_allclose(state.arms[side].instrument, [measured] * 2, atol=JAW_QUANTUM)
        assert driver.last_gripper[side]["actpos"] == jaw_to_gripper(measured)
    # unchanged opening: no gripper traffic; a changed one: one command
    driver.send_targets(q, jaws)
    assert emu["left"].counts["set_gripper_position"] == 1
    driver.send_targets(q, np.array([[0.6, 0.6], [0.1, 0.1]]))
    assert emu["left"].counts["set_gripper_position"] == 2
    assert emu["right"].counts["set_gripper_position"] == 1
    assert driver.gripper_commands == 3


def test_instrument_without_reading(make_driver, emu):
    driver = make_driver(read_instrument=False)
    driver.connect()
    assert np.isnan(driver.read_state().instrument()).all()  # nothing commanded yet
    q = driver.read_state().joints()
    driver.send_targets(q, np.array([[0.3, 0.3], [0.4, 0.4]]))
    np.testing.assert_allclose(driver.read_state().instrument(), [[0.3, 0.3], [0.4, 0.4]])
    assert emu["left"].counts["get_gripper_state"] == 0


def test_disconnect_is_idempotent(make_driver, emu):
    driver = make_driver()
    driver.disconnect()  # never connected
    driver.stop()  # not connected: a no-op, no error
    driver.connect()
    driver.disconnect()
    driver.disconnect()
    assert not driver.connected
    with pytest.raises(ConnectionLost):
        driver.read_state()
    with pytest.raises(ConnectionLost):
        driver.send_targets(np.zeros((2, 6)), np.zeros((2, 2)))
    with driver:  # the context manager connects, stops and disconnects
        assert driver.connected
    assert not driver.connected
    assert emu["left"].counts["set_arm_stop"] == 1


def test_refused_connection_is_clear(make_driver, emu):
    port = free_port()
    driver = make_driver(addresses={"left": emu.addresses()["left"], "right": ("127.0.0.1", port)})
    t0 = time.monotonic()
    with pytest.raises(ConnectionLost) as info:
        driver.connect()
    assert time.monotonic() - t0 < 2.0
    assert info.value.arm == "right"
    assert f"127.0.0.1:{port}" in str(info.value) and "right" in str(info.value)
    assert not driver.connected  # the left arm's connection was closed again
    assert emu["left"].client_count == 0 or _eventually(lambda: emu["left"].client_count == 0)


def _eventually(predicate, timeout=1.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_many_connect_disconnect_cycles(make_driver, emu):
    driver = make_driver()
    driver.connect()
    driver.read_state()
    driver.disconnect()
    baseline = process_resources()
    for _ in range(6):
        driver.connect()
        driver.read_state()
        driver.send_targets(driver.read_state().joints(), np.full((2, 2), 0.2))
        driver.disconnect()
    refused = RealManDriver(("127.0.0.1", free_port()), ("127.0.0.1", free_port()))
    for _ in range(30):
        with pytest.raises(ConnectionLost):
            refused.connect()
    # a leak stays; a socket or thread the SDK is still closing under load goes within seconds
    def bounded():
        threads, fds = process_resources()
        return threads <= baseline[0] + 1 and fds <= baseline[1] + 1

    assert _eventually(bounded, timeout=5.0), (baseline, process_resources())
    assert _eventually(lambda: emu["left"].client_count == 0 and emu["right"].client_count == 0)


def test_stop_never_raises(driver, emu, caplog):
    emu.stop()
    with caplog.at_level(logging.ERROR, logger="tdhd_rl.envs.hardware.realman"):
        driver.stop()
        driver.stop()
    assert any("rm_set_arm_stop" in r.getMessage() for r in caplog.records)


def test_send_rejects_non_finite(driver, emu):
    with pytest.raises(ValueError):
        driver.send_targets(np.full((2, 6), np.nan), np.zeros((2, 2)))
    assert emu["left"].counts["movej_canfd"] == 0


def test_missing_sdk_message(monkeypatch):
    from tdhd_rl.envs.hardware import realman

    monkeypatch.setattr(realman, "_SDK", None)
    monkeypatch.setitem(sys.modules, "Robotic_Arm", None)
    monkeypatch.setitem(sys.modules, "Robotic_Arm.rm_robot_interface", None)
    with pytest.raises(ImportError, match=r'pip install "tdhd_rl\[hardware\]"'):
        RealManDriver().connect()


def test_realtime_emulator_steps_physics(sdk, sim):
    with DualRealManEmulator(sim, realtime=True) as emu:
        driver = RealManDriver(**emu.addresses())
        with driver:
            start_steps = sim.steps
            q = driver.read_state().joints()
            target = q + 0.1
            driver.send_targets(target, np.full((2, 2), 0.2))
            assert _eventually(lambda: np.abs(driver.read_state().joints() - target).max() < 0.02, timeout=3.0)
            assert sim.steps > start_steps
    assert not emu.physics.running


@pytest.mark.parametrize("realtime", [True, False])
def test_blocking_gripper_command(sdk, sim, realtime):
    with DualRealManEmulator(sim, realtime=realtime) as emu:
        driver = RealManDriver(**emu.addresses())
        with driver:
            arm = driver._arms["left"]
            t0 = time.monotonic()
            assert arm.rm_set_gripper_position(800, True, 3) == 0  # waits for the completion
            assert time.monotonic() - t0 < 3.0
            if realtime:  # the completion came when the jaws arrived
                assert sim.read("left").instrument.mean() == pytest.approx(gripper_to_jaw(800), abs=0.03)


# -- the emulator on its own (no SDK) ----------------------------------------------------------------
def _exchange(port, lines, expect):
    """Send raw lines; return the ``expect`` reply objects."""
    with socket.create_connection(("127.0.0.1", port), timeout=2.0) as s:
        for line in lines:
            s.sendall(line + b"\r\n")
        buf, replies = b"", []
        while len(replies) < expect:
            buf += s.recv(65536)
            while b"\r\n" in buf:
                line, buf = buf.split(b"\r\n", 1)
                replies.append(json.loads(line))
        return replies


def test_emulator_unknown_and_malformed(sim):
    with RealManEmulator(sim, "left") as emu:
        replies = _exchange(emu.port, [
            b'{"command":"set_joint_teach"}', b"not json", b'{"no_command":1}', b'{"command":"movej_canfd","joint":"x"}',
            b'{"command":"set_arm_stop"}',
        ], expect=1)
        assert replies == [{"command": "set_arm_stop", "arm_stop": True}]
        assert emu.counts["unknown"] == 1 and emu.counts["malformed"] == 3
        assert emu.unknown[-1] == b'{"command":"set_joint_teach"}'


def test_emulator_reply_formats(sim):
    with RealManEmulator(sim, "right") as emu:
        state, gripper, ack, bad, cleared = _exchange(emu.port, [
            b'{"command":"get_current_arm_state"}', b'{"command":"get_gripper_state"}',
            b'{"command":"set_gripper_position","position":1000,"block":false}',
            b'{"command":"set_gripper_position","position":0,"block":false}', b'{"command":"clear_system_err"}',
        ], expect=5)
    assert state["state"] == "current_arm_state" and len(state["arm_state"]["joint"]) == 6
    assert all(isinstance(v, int) for v in state["arm_state"]["joint"] + state["arm_state"]["pose"])
    assert gripper["command"] == "get_gripper_state" and gripper["actpos"] == jaw_to_gripper(0.2)
    assert ack == {"command": "set_gripper", "state": True} and bad == {"command": "set_gripper", "state": False}
    assert sim.target("right")[1] == pytest.approx([JAW_LIMIT, JAW_LIMIT])
    assert cleared == {"command": "clear_system_err", "clear_state": True}


def test_emulator_restart_same_port(sim):
    emu = RealManEmulator(sim, "left").start()
    port = emu.port
    emu.stop()
    emu.start()
    try:
        assert emu.port == port
        assert _exchange(port, [b'{"command":"set_arm_stop"}'], expect=1)[0]["arm_stop"] is True
    finally:
        emu.stop()


def test_emulator_reply_delay_and_drop(sim):
    with RealManEmulator(sim, "left") as emu:
        emu.reply_delay = 0.1
        t0 = time.monotonic()
        _exchange(emu.port, [b'{"command":"set_arm_stop"}'], expect=1)
        assert time.monotonic() - t0 >= 0.1
        emu.reply_delay = 0.0
        emu.drop_next(1)
        replies = _exchange(emu.port, [b'{"command":"get_install_pose"}', b'{"command":"set_arm_stop"}'], expect=1)
        assert replies == [{"command": "set_arm_stop", "arm_stop": True}] and emu.pending_drops == 0


def test_euler_convention():
    rng = np.random.default_rng(0)
    for _ in range(20):
        euler = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        quat = p.getQuaternionFromEuler(euler.tolist())
        np.testing.assert_allclose(quat_to_euler_xyz(quat), euler, atol=1e-9)
        np.testing.assert_allclose(quat_to_euler_xyz(quat), p.getEulerFromQuaternion(quat), atol=1e-9)


def test_gripper_mapping():
    assert jaw_to_gripper(0.0) == GRIPPER_MIN and jaw_to_gripper(JAW_LIMIT) == GRIPPER_MAX
    assert jaw_to_gripper(-1.0) == GRIPPER_MIN and jaw_to_gripper(5.0) == GRIPPER_MAX
    assert gripper_to_jaw(GRIPPER_MIN) == 0.0 and gripper_to_jaw(GRIPPER_MAX) == pytest.approx(JAW_LIMIT)
    for jaw in np.linspace(0.0, JAW_LIMIT, 37):
        assert gripper_to_jaw(jaw_to_gripper(jaw)) == pytest.approx(jaw, abs=JAW_QUANTUM / 2 + 1e-12)


def test_driver_error_codes(make_driver):
    driver = make_driver(addresses={"left": ("10.0.0.1", 1), "right": ("10.0.0.2", 2)})
    assert isinstance(driver._error("left", "rm_x", -2), DriverTimeout)
    assert isinstance(driver._error("left", "rm_x", -1), ConnectionLost)
    err = driver._error("right", "rm_x", 1)
    assert type(err) is DriverError and err.code == 1 and err.arm == "right"
    assert "10.0.0.2:2" in str(err) and "controller returned false" in str(err)
