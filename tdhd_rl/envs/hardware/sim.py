"""The simulated platform behind the driver interface: :class:`SimArms` (the PyBullet scene's
two arms as a thread-safe joint-level backend, shared by :class:`SimDriver` and the RealMan
controller emulator) and :class:`SimDriver`.
"""
from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from tdhd_rl.envs.hardware.driver import (
    ARMS,
    ArmState,
    ConnectionLost,
    DualArmDriver,
    RobotState,
)
from tdhd_rl.envs.needle_scene import NeedleScene
from tdhd_rl.envs.scene import PlatformScene

__all__ = ["SimArms", "SimDriver"]


class SimArms:
    """Joint-level access to the arms of a :class:`~tdhd_rl.envs.scene.PlatformScene` (any suite's scene).

    Every call takes the same lock, so a physics thread, an emulator's socket threads and a
    driver can share one scene. ``step()`` advances one control period (``cfg.substeps``
    physics steps at 240 Hz, grasp model included).

    Args:
        scene: the scene to drive; a fresh needle scene by default.
        clock: the host monotonic clock stamped on readings.
    """

    def __init__(self, scene: PlatformScene | None = None, *, clock: Callable[[], float] = time.monotonic):
        self.scene = scene if scene is not None else NeedleScene()
        self.clock = clock
        self.lock = threading.RLock()
        self.sim_time = 0.0  #: simulated seconds since construction (the "device" clock)
        self.steps = 0
        #: callables run after every control period, under the lock (a simulated tracker's record)
        self.on_step: list[Callable[[], None]] = []
        self._targets = {}
        with self.lock:
            for side in ARMS:
                self._targets[side] = (self.scene.arm_joints(side).copy(), self.scene.jaw_angles(side).copy())

    @property
    def dt(self) -> float:
        return 1.0 / self.scene.cfg.control_hz

    def read(self, side: str) -> ArmState:
        with self.lock:
            return ArmState(
                joints=self.scene.arm_joints(side).copy(),
                instrument=self.scene.jaw_angles(side).copy(),
                host_time=self.clock(),
                device_time=self.sim_time,
            )

    def tcp_pose(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Measured TCP position [m] and quaternion (x, y, z, w) in the world frame."""
        with self.lock:
            return self.scene.tcp_pose(side)

    def command(self, side: str, joints, instrument) -> None:
        """Position targets the joint motors track from the next physics step."""
        joints = np.asarray(joints, dtype=float).reshape(6)
        instrument = np.asarray(instrument, dtype=float).reshape(2)
        if not (np.isfinite(joints).all() and np.isfinite(instrument).all()):
            raise ValueError(f"SimArms.command({side!r}): non-finite target {joints.tolist()} {instrument.tolist()}")
        with self.lock:
            self._targets[side] = (joints.copy(), instrument.copy())
            self.scene.command_joints(side, joints, instrument)

    def hold(self, side: str) -> None:
        """Stop: the motors hold the measured joints (what a controller's stop does)."""
        with self.lock:
            self.command(side, self.scene.arm_joints(side), self.scene.jaw_angles(side))

    def target(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        with self.lock:
            q, jaw = self._targets[side]
            return q.copy(), jaw.copy()

    def step(self) -> None:
        with self.lock:
            self.scene.step_physics()
            self.sim_time += self.dt
            self.steps += 1
            for hook in self.on_step:
                hook()


class SimDriver(DualArmDriver):
    """The PyBullet scene behind the driver interface, in lockstep: every ``send_targets``
    advances the simulation by one control period (``stop`` holds the measured pose and
    advances one period too). The env's safety layer, watchdog and pacing run exactly as they
    do in front of the robot.

    Args:
        arms: the simulated arms (a :class:`SimArms`), or ``None`` for a fresh needle scene.
        lockstep: advance the physics on every command (``True``); with ``False`` something
            else steps ``arms`` (a physics thread, a test).
    """

    def __init__(self, arms: SimArms | None = None, *, lockstep: bool = True):
        self.sim = arms if arms is not None else SimArms()
        self.lockstep = bool(lockstep)
        self._connected = False
        self.commands_sent = 0
        self.stops = 0

    @property
    def scene(self) -> PlatformScene:
        return self.sim.scene

    @property
    def connected(self) -> bool:
        return self._connected

    def connect(self) -> None:
        self._connected = True

    def _check(self) -> None:
        if not self._connected:
            raise ConnectionLost("SimDriver: not connected (call connect() first)")

    def read_state(self) -> RobotState:
        self._check()
        return RobotState({side: self.sim.read(side) for side in ARMS})

    def send_targets(self, joints: np.ndarray, instrument: np.ndarray) -> None:
        self._check()
        joints = np.asarray(joints, dtype=float).reshape(2, 6)
        instrument = np.asarray(instrument, dtype=float).reshape(2, 2)
        for i, side in enumerate(ARMS):
            self.sim.command(side, joints[i], instrument[i])
        self.commands_sent += 1
        if self.lockstep:
            self.sim.step()

    def stop(self) -> None:
        if not self._connected:
            return
        for side in ARMS:
            self.sim.hold(side)
        self.stops += 1
        if self.lockstep:
            self.sim.step()

    def disconnect(self) -> None:
        self._connected = False
