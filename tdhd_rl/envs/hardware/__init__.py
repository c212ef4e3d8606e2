"""The hardware half: a TorchRL env over the real dual-arm platform (or a stand-in of it).

>>> from tdhd_rl.envs.hardware import make_sim_hardware_env
>>> env = make_sim_hardware_env(task="needle_reach")      # doctest: +SKIP
>>> from torchrl.envs.utils import check_env_specs
>>> check_env_specs(env)                                  # doctest: +SKIP

Pieces: the driver interface (:mod:`.driver`), backends (:class:`SimDriver`,
:class:`RealManDriver`, :class:`FaultInjectingDriver`), the RealMan controller emulator
(:mod:`.emulator`), the safety filter (:mod:`.safety`), the watchdog / e-stop / pacer
(:mod:`.runtime`), camera sources (:mod:`.cameras`), object trackers of the state
observation modes (:mod:`.tracker`), recording and teleoperation (:mod:`.record`). See
docs/hardware.md.
"""
from __future__ import annotations

from tdhd_rl.envs.hardware.cameras import (
    CameraFrame,
    CameraSource,
    FakeCamera,
    SimCamera,
    StaleFrameError,
)
from tdhd_rl.envs.hardware.driver import (
    ARMS,
    ArmState,
    ConnectionLost,
    DriverError,
    DriverTimeout,
    DualArmDriver,
    RobotState,
)
from tdhd_rl.envs.hardware.env import HardwareConfig, HardwareDualArmEnv
from tdhd_rl.envs.hardware.factory import BACKENDS, make_hardware_env
from tdhd_rl.envs.hardware.kinematics import ArmKinematics
from tdhd_rl.envs.hardware.runtime import (
    DeadlinePacer,
    EStop,
    EStopEngaged,
    FaultInjectingDriver,
    StaleStateError,
    Watchdog,
)
from tdhd_rl.envs.hardware.safety import (
    CLAMP_FLAGS,
    FilterResult,
    NonFiniteCommand,
    SafetyFilter,
    SafetyLimits,
)
from tdhd_rl.envs.hardware.sim import SimArms, SimDriver
from tdhd_rl.envs.hardware.tracker import ObjectTracker, SimObjectTracker

__all__ = [
    "ARMS",
    "BACKENDS",
    "CLAMP_FLAGS",
    "ArmKinematics",
    "ArmState",
    "CameraFrame",
    "CameraSource",
    "ConnectionLost",
    "DeadlinePacer",
    "DriverError",
    "DriverTimeout",
    "DualArmDriver",
    "EStop",
    "EStopEngaged",
    "FakeCamera",
    "FaultInjectingDriver",
    "FilterResult",
    "HardwareConfig",
    "HardwareDualArmEnv",
    "NonFiniteCommand",
    "ObjectTracker",
    "RobotState",
    "SafetyFilter",
    "SafetyLimits",
    "SimArms",
    "SimCamera",
    "SimDriver",
    "SimObjectTracker",
    "StaleFrameError",
    "StaleStateError",
    "Watchdog",
    "make_hardware_env",
    "make_sim_cameras",
    "make_sim_hardware_env",
]


def make_sim_cameras(sim: SimArms) -> dict:
    """The three views of a simulated scene as camera sources."""
    from tdhd_rl import keys

    return {cam: SimCamera(sim, cam, clock=sim.clock) for cam in keys.CAMERAS}


def make_sim_hardware_env(task: str = "needle", *, observation: str | None = None, image_size=(64, 64), seed: int | None = 0,
                          config: dict | None = None, limits: dict | None = None, faults: dict | None = None,
                          tracker: dict | None = None) -> HardwareDualArmEnv:
    """The hardware env over :class:`SimDriver` (lockstep, unpaced): the whole hardware stack
    (safety filter, watchdog, e-stop, stale-state checks) against the simulated platform; the
    needle (or lesion) is re-placed at every reset from ``seed``. ``config``:
    :class:`HardwareConfig` fields; ``observation`` and ``tracker`` (the simulated
    :class:`SimObjectTracker`'s :class:`~tdhd_rl.envs.tracking.Tracker` fields) as in
    :func:`make_hardware_env`."""
    return make_hardware_env("sim", task, observation=observation, image_size=image_size, seed=seed, hardware=config,
                             limits=limits, faults=faults, tracker=tracker)
