"""The RealMan backend: :class:`RealManDriver`, over RealMan's vendor SDK (``Robotic_Arm`` on
PyPI, a Python wrapper around the C library ``libapi_c``), one controller connection per arm.

Units on the SDK side: joints in degrees, TCP pose in metres and radians, gripper opening as a
dimensionless position ``1`` .. ``1000``. On this driver's side (see
:mod:`tdhd_rl.envs.hardware.driver`): radians, seconds, two jaw angles per instrument.

**Instrument.** The SDK's end-effector interface is a single-axis gripper
(``rm_set_gripper_position`` / ``rm_get_gripper_state``). Both jaws of an arm's instrument
always get the same opening in this project, so the driver maps the jaw opening
``[0, JAW_LIMIT]`` rad linearly onto gripper positions ``[1, 1000]`` (:func:`jaw_to_gripper`,
:func:`gripper_to_jaw`; one step is ``JAW_LIMIT / 999`` = 0.0007 rad): it commands the mean of
the two jaw targets and reports the measured position (``actpos``) as both jaws. Motor-pack
instruments (the dVRK-style wrist and jaw packs of the paper) are not driven through this
interface and would need their own mapping.

**Bus traffic.** Per ``send_targets``: one ``movej_canfd`` per arm (pass-through, no reply) and
a ``set_gripper_position`` (one round trip) only for an arm whose gripper position changed since
the last one sent. Per ``read_state``: ``get_current_arm_state`` and, with
``read_instrument=True``, ``get_gripper_state`` per arm (two round trips per arm).

**The SDK's process-wide state.** ``rm_init`` (the first ``RoboticArm(mode)``) runs once per
process (:func:`load_sdk`), in single-thread mode: each call sends its request and reads its
reply in the calling thread. The SDK's dual- and triple-thread modes add a receive thread
(``thread_socket_receive``) that returns for good when its ``select`` fails with anything but
``EINTR``; a handle deleted while that thread builds its descriptor set (a reconnect after the
controller closed the link) makes it fail with ``EBADF``, and from then on no call in the process
gets a reply (``tests/test_realman.py::test_repeated_controller_restarts``,
docs/realman_protocol.md).
``RoboticArm.rm_destroy()`` stops the SDK for good (a later ``rm_init`` does not bring
connections back in SDK 1.1.6), so this module never calls it. ``rm_set_timeout`` is global to
the process: every connected driver shares the last value set. :meth:`RealManDriver.connect`
performs the handshake under ``connect_timeout_ms`` and only then sets ``timeout_ms`` for the
control calls.
"""
from __future__ import annotations

import contextlib
import io
import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from tdhd_rl.envs.hardware.driver import (
    ARMS,
    SDK_ERRORS,
    ArmState,
    ConnectionLost,
    DriverError,
    DriverTimeout,
    DualArmDriver,
    RobotState,
)
from tdhd_rl.envs.platform import JAW_LIMIT

__all__ = ["GRIPPER_MAX", "GRIPPER_MIN", "RealManDriver", "gripper_to_jaw", "jaw_to_gripper", "load_sdk"]

log = logging.getLogger(__name__)

#: gripper opening range of the SDK's ``rm_set_gripper_position`` (dimensionless)
GRIPPER_MIN, GRIPPER_MAX = 1, 1000

_INSTALL_HINT = 'pip install "tdhd_rl[hardware]"'
_SDK_LOCK = threading.Lock()
_SDK = None  # the imported Robotic_Arm.rm_robot_interface module, once rm_init has run


def jaw_to_gripper(jaw: float) -> int:
    """Jaw opening [rad] (``0`` .. ``JAW_LIMIT``) -> gripper position (``1`` .. ``1000``)."""
    frac = min(max(float(jaw) / JAW_LIMIT, 0.0), 1.0)
    return round(GRIPPER_MIN + frac * (GRIPPER_MAX - GRIPPER_MIN))


def gripper_to_jaw(position: float) -> float:
    """Gripper position (``1`` .. ``1000``) -> jaw opening [rad] (``0`` .. ``JAW_LIMIT``)."""
    frac = (float(position) - GRIPPER_MIN) / (GRIPPER_MAX - GRIPPER_MIN)
    return min(max(frac, 0.0), 1.0) * JAW_LIMIT


def load_sdk():
    """Import RealMan's SDK and initialise it once for this process (``rm_init`` in
    single-thread mode, see the module docstring); returns the ``Robotic_Arm.rm_robot_interface``
    module."""
    global _SDK
    with _SDK_LOCK:
        if _SDK is not None:
            return _SDK
        try:
            from Robotic_Arm import rm_robot_interface as rm
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError(
                f"RealManDriver needs RealMan's SDK (the Robotic_Arm package): {_INSTALL_HINT}"
            ) from exc
        out = io.StringIO()
        with contextlib.redirect_stdout(out):  # it prints the C API version
            rm.RoboticArm(rm.rm_thread_mode_e.RM_SINGLE_MODE_E)
        log.debug("RealMan SDK initialised: %s", out.getvalue().strip())
        _SDK = rm
        return rm


def _set_timeout(rm, ms: int) -> None:
    rm.RoboticArm().rm_set_timeout(int(ms))  # a RoboticArm() without a mode only wraps the call


class RealManDriver(DualArmDriver):
    """Both arms through RealMan's ``Robotic_Arm`` SDK, one controller (one ``RoboticArm``
    handle) per arm.

    Args:
        left, right: ``(ip, port)`` of each arm's controller.
        timeout_ms: the SDK's reply timeout for control calls (process-wide, see the module
            docstring). A call that gets no reply in time raises :class:`DriverTimeout`.
        connect_timeout_ms: the reply timeout during the connection handshake.
        follow: ``movej_canfd``'s follow mode (``True``: high follow, needs a command period
            of at most 10 ms on the robot; ``False``: low follow, smoothed by the controller).
        retries: how many times a call with a reply that timed out (-2) is repeated before
            :class:`DriverTimeout` is raised (only the idempotent ones: state reads and
            gripper positions; ``movej_canfd`` has no reply).
        read_instrument: read the gripper's measured position on every ``read_state``
            (``get_gripper_state``); with ``False`` the measured instrument is the last
            commanded opening (no measurement; one round trip per arm less).
        clock: the host monotonic clock stamped on readings (``host_time``).
        sdk_log_level: the SDK's own log level (0 debug: prints every JSON it sends and
            receives; 3 errors only).

    Errors: a nonzero SDK return code raises :class:`ConnectionLost` for -1 (sending failed:
    the link is down; :meth:`reconnect` brings it back), :class:`DriverTimeout` for -2 and
    :class:`DriverError` otherwise, each naming the arm, its address, the SDK call and the
    code's meaning (:data:`~tdhd_rl.envs.hardware.driver.SDK_ERRORS`). After the controller
    drops the connection the first call times out (-2) and the following ones fail to send
    (-1), so with ``retries >= 1`` a lost link surfaces as :class:`ConnectionLost`.

    Attributes:
        last_pose: per arm, the TCP pose of the last reading ``[x, y, z (m), rx, ry, rz (rad)]``
            in the controller's work frame.
        last_gripper: per arm, the last ``rm_get_gripper_state`` dictionary.
        gripper_commands: ``set_gripper_position`` calls made since construction.
    """

    def __init__(
        self,
        left: tuple[str, int] = ("192.168.1.18", 8080),
        right: tuple[str, int] = ("192.168.1.19", 8080),
        *,
        timeout_ms: int = 100,
        connect_timeout_ms: int = 1000,
        follow: bool = False,
        retries: int = 1,
        read_instrument: bool = True,
        clock: Callable[[], float] = time.monotonic,
        sdk_log_level: int = 3,
    ):
        self.addresses = {"left": (str(left[0]), int(left[1])), "right": (str(right[0]), int(right[1]))}
        self.timeout_ms = int(timeout_ms)
        self.connect_timeout_ms = int(connect_timeout_ms)
        self.follow = bool(follow)
        self.retries = max(int(retries), 0)
        self.read_instrument = bool(read_instrument)
        self.clock = clock
        self.sdk_log_level = int(sdk_log_level)
        self._lock = threading.RLock()
        self._arms: dict[str, object] = {}
        self._sent_gripper: dict[str, int | None] = {side: None for side in ARMS}
        self._commanded_jaws = {side: None for side in ARMS}
        self.last_pose: dict[str, np.ndarray] = {}
        self.last_gripper: dict[str, dict] = {}
        self.gripper_commands = 0

    # -- connection -------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return len(self._arms) == len(ARMS)

    def connect(self) -> None:
        """Open both controllers' connections (the SDK's handshake: software info, frames,
        joint limits, DH parameters). Raises :class:`ConnectionLost` naming the arm and address
        when one cannot be opened; then neither is left open."""
        with self._lock:
            if self.connected:
                return
            rm = load_sdk()
            _set_timeout(rm, self.connect_timeout_ms)
            try:
                for side in ARMS:
                    if side not in self._arms:
                        self._arms[side] = self._open(rm, side)
            except BaseException:
                self._close_all()
                raise
            finally:
                _set_timeout(rm, self.timeout_ms)
            self._sent_gripper = {side: None for side in ARMS}

    def _open(self, rm, side: str):
        ip, port = self.addresses[side]
        arm = rm.RoboticArm()
        handle = arm.rm_create_robot_arm(ip, port, level=self.sdk_log_level)
        if handle.id == -1:
            with contextlib.suppress(Exception):
                arm.rm_delete_robot_arm()  # releases the failed handle's socket
            raise ConnectionLost(
                f"RealManDriver: cannot connect to the {side} arm's controller at {ip}:{port} "
                f"(nothing listening, unreachable, or the handshake got no reply within "
                f"{self.connect_timeout_ms} ms)",
                code=-1, arm=side,
            )
        if arm.arm_dof != 6:
            with contextlib.suppress(Exception):
                arm.rm_delete_robot_arm()
            raise DriverError(
                f"RealManDriver: the {side} arm's controller at {ip}:{port} reports {arm.arm_dof} joints, expected 6",
                arm=side,
            )
        log.info("RealManDriver: %s arm connected (%s:%d, handle %d)", side, ip, port, handle.id)
        return arm

    def _close_all(self) -> None:
        arms, self._arms = self._arms, {}
        for side, arm in arms.items():
            try:
                ret = arm.rm_delete_robot_arm()
                if ret != 0:
                    log.warning("RealManDriver: rm_delete_robot_arm (%s arm) returned %d", side, ret)
            except Exception:
                log.exception("RealManDriver: rm_delete_robot_arm (%s arm) failed", side)

    def disconnect(self) -> None:
        """Close both connections (``rm_delete_robot_arm``); does nothing when not connected."""
        with self._lock:
            self._close_all()

    # -- errors -----------------------------------------------------------------------------------
    def _error(self, side: str, call: str, code: int) -> DriverError:
        ip, port = self.addresses[side]
        meaning = SDK_ERRORS.get(code, "unknown return code")
        message = f"RealManDriver: {call} on the {side} arm ({ip}:{port}) returned {code}: {meaning}"
        if code == -2:
            return DriverTimeout(message, code=code, arm=side)
        if code == -1:
            return ConnectionLost(message + "; reconnect()", code=code, arm=side)
        return DriverError(message, code=code, arm=side)

    def _arm(self, side: str):
        arm = self._arms.get(side)
        if arm is None:
            ip, port = self.addresses[side]
            raise ConnectionLost(f"RealManDriver: the {side} arm ({ip}:{port}) is not connected (connect() first)", arm=side)
        return arm

    def _call(self, side: str, name: str, *args, retry: bool = True):
        arm = self._arm(side)
        attempts = 1 + (self.retries if retry else 0)
        for attempt in range(attempts):
            result = getattr(arm, name)(*args)
            code = result[0] if isinstance(result, tuple) else result
            if code == 0:
                return result
            if code == -2 and attempt + 1 < attempts:
                log.debug("RealManDriver: %s (%s arm) timed out, retrying", name, side)
                continue
            raise self._error(side, name, code)
        raise AssertionError("unreachable")

    # -- state and commands -----------------------------------------------------------------------
    def read_state(self) -> RobotState:
        arms = {}
        for side in ARMS:
            _, state = self._call(side, "rm_get_current_arm_state")
            host_time = self.clock()
            joints = np.radians(np.asarray(state["joint"][:6], dtype=float))
            error = next((int(e) for e in state["err"]["err"] if int(e) != 0), 0)
            self.last_pose[side] = np.asarray(state["pose"], dtype=float)
            if self.read_instrument:
                _, gripper = self._call(side, "rm_get_gripper_state")
                self.last_gripper[side] = gripper
                jaw = gripper_to_jaw(gripper["actpos"])
                instrument = np.array([jaw, jaw])
            else:
                commanded = self._commanded_jaws[side]
                instrument = np.full(2, np.nan) if commanded is None else commanded.copy()
            arms[side] = ArmState(joints=joints, instrument=instrument, host_time=host_time, error=error)
        return RobotState(arms)

    def send_targets(self, joints: np.ndarray, instrument: np.ndarray) -> None:
        """``movej_canfd`` to both arms (degrees), then ``set_gripper_position`` for each arm
        whose gripper position changed."""
        joints = np.asarray(joints, dtype=float).reshape(2, 6)
        instrument = np.asarray(instrument, dtype=float).reshape(2, 2)
        if not (np.isfinite(joints).all() and np.isfinite(instrument).all()):
            raise ValueError(f"RealManDriver.send_targets: non-finite target {joints.tolist()} {instrument.tolist()}")
        arms = {side: self._arm(side) for side in ARMS}
        for i, side in enumerate(ARMS):
            code = arms[side].rm_movej_canfd(np.degrees(joints[i]).tolist(), self.follow)
            if code != 0:
                raise self._error(side, "rm_movej_canfd", code)
        for i, side in enumerate(ARMS):
            position = jaw_to_gripper(float(np.mean(instrument[i])))
            if position != self._sent_gripper[side]:
                # non-blocking; a nonzero timeout makes the SDK wait for the controller's receipt
                self._call(side, "rm_set_gripper_position", position, False, 1)
                self._sent_gripper[side] = position
                self.gripper_commands += 1
            self._commanded_jaws[side] = instrument[i].copy()

    def stop(self) -> None:
        """``rm_set_arm_stop`` on both arms (the controller stops at the joints' fastest rate and
        holds). Never raises: failures are logged."""
        with self._lock:
            arms = dict(self._arms)
        if not arms:
            log.debug("RealManDriver.stop: not connected")
            return
        for side, arm in arms.items():
            try:
                code = arm.rm_set_arm_stop()
                if code != 0:
                    log.error("%s", self._error(side, "rm_set_arm_stop", code))
            except Exception:
                log.exception("RealManDriver: rm_set_arm_stop on the %s arm failed", side)

    def clear_error(self) -> None:
        """Clear the controllers' system errors (``rm_clear_system_err``)."""
        for side in ARMS:
            self._call(side, "rm_clear_system_err")
