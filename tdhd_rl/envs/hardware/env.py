"""``HardwareDualArmEnv``: the dual-arm platform as a TorchRL env, with the observation and
action specs of the simulated task envs, over any :class:`DualArmDriver`."""
from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from tdhd_rl import keys
from tdhd_rl.observation import mode_parts
from tdhd_rl.envs.geometry import tool_rotvec
from tdhd_rl.envs.hardware.cameras import CameraSource, StaleFrameError
from tdhd_rl.envs.hardware.driver import (
    ARMS,
    ConnectionLost,
    DriverError,
    DriverTimeout,
    DualArmDriver,
    RobotState,
)
from tdhd_rl.envs.hardware.kinematics import ArmKinematics
from tdhd_rl.envs.hardware.runtime import (
    DeadlinePacer,
    EStop,
    StaleStateError,
    Watchdog,
)
from tdhd_rl.envs.hardware.tracker import ObjectTracker
from tdhd_rl.envs.hardware.safety import (
    CLAMP_FLAGS,
    NonFiniteCommand,
    SafetyFilter,
    SafetyLimits,
)
from tdhd_rl.envs.platform import JAW_LIMIT, SceneConfig
from tdhd_rl.envs.scene import shape_tcp_command
from tdhd_rl.envs.tasks import SUITES, TASKS
from tdhd_rl.envs.tasks.spec import SAFETY_FLAGS, task_specs

__all__ = ["TCP_FLAGS", "HardwareConfig", "HardwareDualArmEnv"]

log = logging.getLogger(__name__)

TCP_FLAGS = ("tcp_workspace", "tcp_velocity", "tcp_jaw")  #: the Cartesian command stage's clamps


@dataclass
class HardwareConfig:
    """Run-time settings of the hardware loop (limits live in :class:`SafetyLimits`)."""

    task: str = "needle"  #: a key of ``tdhd_rl.envs.TASKS``: stages, instructions, time limit
    #: ``image`` (the camera views), ``state`` (the object tracker's report instead) or ``image+state``
    observation: str = "image"
    image_size: tuple = (64, 64)  #: (height, width) every camera must deliver
    control_hz: float = 30.0
    max_steps: int | None = None  #: time limit; default the task's
    watchdog_timeout: float | None = None  #: [s] default two control periods
    max_state_age: float = 0.1  #: [s] older robot state raises, stops and ends the episode
    max_frame_age: float = 0.2  #: [s] older camera frames do the same
    read_retries: int = 3  #: state reads retried after a timeout before giving up
    reconnects: int = 2  #: reconnect attempts after a lost connection
    home_tolerance: float = 0.01  #: [rad] reset ends when every joint is this close to home
    home_timeout: float = 15.0  #: [s] reset fails (and stops) if home is not reached in time
    home_instrument: float = 0.8 * JAW_LIMIT  #: jaw opening at the start of an episode [rad]
    pace: bool = True  #: deadline-paced loop at control_hz (off only for lockstep simulation)
    diagnostics: bool = True  #: add the ("hardware", ...) entries to the output

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"HardwareConfig: unknown task {self.task!r}; choose one of {sorted(TASKS)}")
        mode_parts(self.observation, name="HardwareConfig.observation")
        if not self.control_hz > 0:
            raise ValueError(f"HardwareConfig: control_hz must be > 0, got {self.control_hz!r}")
        for name in ("max_state_age", "max_frame_age", "home_tolerance", "home_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"HardwareConfig: {name} must be > 0, got {getattr(self, name)!r}")
        if self.watchdog_timeout is not None and not self.watchdog_timeout > 0:
            raise ValueError(f"HardwareConfig: watchdog_timeout must be > 0 s, got {self.watchdog_timeout!r}")
        if self.read_retries < 0 or self.reconnects < 0:
            raise ValueError(f"HardwareConfig: read_retries and reconnects must be >= 0, got {self.read_retries}, {self.reconnects}")
        if not 0 <= self.home_instrument <= JAW_LIMIT:
            raise ValueError(f"HardwareConfig: home_instrument must be in [0, {JAW_LIMIT}], got {self.home_instrument!r}")


class HardwareDualArmEnv(EnvBase):
    """The real (or emulated, or simulated) dual-arm platform behind a driver, with the
    simulated task envs' specs: a policy trained in simulation runs on it unchanged.

    One ``step`` reads the state (retrying timeouts, reconnecting lost links), shapes the
    14-D TCP command exactly as the simulator does (workspace box, TCP speed, jaw rate), solves
    IK from the measured joints, passes the joint/instrument targets through the
    :class:`SafetyFilter`, waits for the control deadline, sends, feeds the watchdog and reads
    the cameras. The clamp flags reach the output at ``("safety", ...)`` (the simulator's
    three) and, with ``diagnostics``, per stage and arm at ``("hardware", "clamp", ...)``,
    with the command actually sent, state and frame ages, camera skew and overrun counts.

    Failures stop the arms before they raise: a non-finite action (``ValueError``, nothing
    sent), an e-stop (:class:`EStopEngaged`, latched until :meth:`reset_estop`), the watchdog
    (it engages the e-stop), stale state or frames (:class:`StaleStateError`, the episode
    ends), a driver error that retries cannot clear. ``with env:`` stops and disconnects.

    With ``config.observation`` ``"state"`` (or ``"image+state"``) the observation carries the
    tracked object state from ``tracker`` at ``("observation", "tracked")`` /
    ``("observation", "tracked_valid")``, read where the cameras would be (reset, rendered steps,
    an episode's end) and held between; in ``"state"`` no camera is read (``cameras`` may be
    empty) and the diagnostics have no frame ages. A report flagged invalid is replaced by the
    last valid one.

    Args:
        driver: the backend.
        cameras: ``{camera: CameraSource}`` for ``exterior`` (RGB-D), ``left_wrist``,
            ``right_wrist`` (image modes).
        tracker: an :class:`~tdhd_rl.envs.hardware.tracker.ObjectTracker` reporting the task's
            suite layout (state modes).
        config: :class:`HardwareConfig` (or a dict of its fields).
        limits: :class:`SafetyLimits` (or a dict).
        kinematics: the arm model (default: the project's RM65 URDF).
        success_fn: optional ``f(env, state) -> {stage: bool}`` (an operator or a perception
            module); without it every stage reads False and episodes end by time limit.
        on_reset: optional hook called at every reset before homing (e.g. re-place objects
            in simulation, prompt an operator).
        clock, sleep: time sources (tests inject them).
        watchdog_thread: run the watchdog in a thread on ``clock`` (default True).
    """

    def __init__(self, driver: DualArmDriver, cameras: dict[str, CameraSource], *, tracker: ObjectTracker | None = None,
                 config: HardwareConfig | dict | None = None,
                 limits: SafetyLimits | dict | None = None, kinematics: ArmKinematics | None = None,
                 success_fn: Callable | None = None, on_reset: Callable[[], None] | None = None,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 watchdog_thread: bool = True, device=None):
        self.hw = config if isinstance(config, HardwareConfig) else HardwareConfig(**dict(config or {}))
        limits = limits if isinstance(limits, SafetyLimits) else SafetyLimits(**dict(limits or {}))
        self._images, self._tracked = mode_parts(self.hw.observation, name="HardwareConfig.observation")
        cameras = dict(cameras or {})
        if self._images:
            missing = [c for c in keys.CAMERAS if c not in cameras]
            if missing:
                raise ValueError(f"HardwareDualArmEnv: cameras {missing} missing; need {list(keys.CAMERAS)}")
            if not getattr(cameras[keys.EXTERIOR], "has_depth", False):
                raise ValueError("HardwareDualArmEnv: the exterior camera must be an RGB-D source (has_depth)")
        self.task = TASKS[self.hw.task]
        suite = SUITES[self.task.suite]
        if self._tracked:
            if not isinstance(tracker, ObjectTracker):
                raise ValueError(
                    f"HardwareDualArmEnv: observation={self.hw.observation!r} needs an ObjectTracker "
                    f"(tdhd_rl.envs.hardware.ObjectTracker), got {tracker!r}"
                )
            if tracker.layout and tuple(tracker.layout) != tuple(suite.tracked_layout):
                raise ValueError(
                    f"HardwareDualArmEnv: the tracker reports {tuple(tracker.layout)}; task {self.task.name!r} "
                    f"needs the {suite.name} suite's tracked_layout {tuple(suite.tracked_layout)}"
                )
        super().__init__(batch_size=torch.Size([]), device="cpu" if device is None else device)
        self.driver, self.cameras, self.tracker = driver, cameras, tracker
        self.tracked_dim = suite.tracked_dim  #: D of ("observation", "tracked")
        self._tracked_value: np.ndarray | None = None
        self._tracked_valid = False
        self.stages = self.task.stages
        self.instructions = [suite.instructions[s] for s in self.stages]
        self.max_steps = int(self.hw.max_steps or self.task.max_steps)
        self.scene_cfg = SceneConfig(image_size=tuple(int(v) for v in self.hw.image_size), control_hz=self.hw.control_hz)
        self.kin = kinematics or ArmKinematics(config=self.scene_cfg)
        self.filter = SafetyFilter(limits, self.kin, dt=1.0 / self.hw.control_hz)
        self.success_fn, self.on_reset = success_fn, on_reset
        self.clock, self.sleep = clock, sleep
        self.estop = EStop(driver)
        period = 1.0 / self.hw.control_hz
        self.watchdog = Watchdog(self.hw.watchdog_timeout or 2 * period, self.estop.engage, clock=clock)
        if watchdog_thread:
            self.watchdog.start()
        self.pacer = DeadlinePacer(self.hw.control_hz, clock=clock, sleep=sleep)
        self.retries = 0
        self.reconnect_count = 0
        self._ended = True
        self._jaw_target = np.full(2, self.hw.home_instrument)
        self._frames: dict | None = None
        self.owned: list = []  #: resources closed with the env (an emulator the factory started)
        self._make_specs()

    # -- specs --------------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        specs = task_specs(self.scene_cfg, self.stages, self.instructions, observation=self.hw.observation,
                           tracked_dim=self.tracked_dim)
        obs = specs["observation"]
        if self.hw.diagnostics:
            flag2 = lambda: Categorical(2, shape=(2,), dtype=torch.bool)
            diag = dict(
                applied_joints=Unbounded((12,)),
                applied_instrument=Unbounded((4,)),
                clamp=Composite({f: flag2() for f in (*TCP_FLAGS, *CLAMP_FLAGS)}),
                state_age=Unbounded((1,)),
                frame_age=Unbounded((len(keys.CAMERAS),)),
                camera_skew=Unbounded((1,)),
                lateness=Unbounded((1,)),
                overruns=Unbounded((1,), dtype=torch.int64),
                retries=Unbounded((1,), dtype=torch.int64),
                host_time=Unbounded((1,), dtype=torch.float64),
            )
            if not self._images:  # no camera is read
                del diag["frame_age"], diag["camera_skew"]
            obs[keys.HARDWARE] = Composite(diag)
        self.observation_spec = obs
        self.state_spec = specs["state"]
        self.action_spec = specs["action"]
        self.reward_spec = specs["reward"]
        self.done_spec = specs["done"]

    # -- driver access with retries --------------------------------------------------------------------
    def _ensure_connected(self) -> None:
        if not self.driver.connected:
            self.driver.connect()

    def _read_state(self) -> RobotState:
        reconnects = attempt = 0
        while True:
            try:
                return self.driver.read_state()
            except DriverTimeout as err:
                attempt += 1
                self.retries += 1
                if attempt > self.hw.read_retries:
                    self._fail(f"state read: {attempt} timeouts in a row ({err})")
                    raise
            except ConnectionLost as err:
                reconnects += 1
                self._reconnect(err, reconnects)
            except DriverError as err:
                self._fail(f"state read failed: {err}")
                raise

    def _reconnect(self, err: ConnectionLost, attempt: int) -> None:
        """Re-open a lost link (attempt ``attempt`` of ``reconnects``); past them, stop and raise ``err``."""
        if attempt > self.hw.reconnects:
            self._fail(f"connection lost and {self.hw.reconnects} reconnects failed ({err})")
            raise err
        log.warning("connection lost (%s); reconnecting (%d/%d)", err, attempt, self.hw.reconnects)
        try:
            self.driver.reconnect()
            self.reconnect_count += 1
        except DriverError as again:
            log.warning("reconnect failed: %s", again)

    def _fail(self, reason: str) -> None:
        """Stop the arms, end the episode (the next step needs a reset)."""
        log.error("%s: stopping the arms", reason)
        self._ended = True
        self.watchdog.disarm()
        try:
            self.driver.stop()
        except Exception as err:  # noqa: BLE001 - the failure path must not raise from its stop
            log.error("driver.stop() failed: %s", err)

    def _check_age(self, state: RobotState) -> float:
        age = self.clock() - state.host_time
        if age > self.hw.max_state_age:
            self._fail(f"robot state is {age * 1e3:.1f} ms old (max {self.hw.max_state_age * 1e3:.1f} ms)")
            raise StaleStateError(f"robot state is {age * 1e3:.1f} ms old (max_state_age {self.hw.max_state_age * 1e3:.1f} ms); arms stopped, episode ended")
        return age

    def _send(self, joints: np.ndarray, instrument: np.ndarray) -> None:
        """Send one filtered command. A command lost to a timeout is not resent (the next
        cycle's supersedes it) unless ``read_retries`` are lost in a row; a lost connection is
        re-opened and the command resent; any other error stops the arms and raises."""
        reconnects = 0
        while True:
            try:
                self.driver.send_targets(joints, instrument)
                self._lost_sends = 0
                break
            except DriverTimeout as err:
                self.retries += 1
                self._lost_sends += 1
                if self._lost_sends > self.hw.read_retries:
                    self._fail(f"{self._lost_sends} commands in a row got no reply ({err})")
                    raise
                break
            except ConnectionLost as err:
                reconnects += 1
                self._reconnect(err, reconnects)
            except DriverError as err:
                self._fail(f"sending the command failed: {err}")
                raise
        self.watchdog.feed()

    _lost_sends = 0

    # -- observation ---------------------------------------------------------------------------------
    def _read_frames(self, render: bool) -> dict:
        if not render and self._frames is not None:
            return self._frames
        h, w = self.scene_cfg.image_size
        frames, stamps = {}, []
        for cam in keys.CAMERAS:
            frame = self.cameras[cam].read()
            if frame.rgb.shape != (h, w, 3) or frame.rgb.dtype != np.uint8:
                raise ValueError(f"camera {cam!r} delivered {frame.rgb.dtype} {frame.rgb.shape}; expected uint8 {(h, w, 3)}")
            now = self.clock()
            age = now - frame.host_time
            if age > self.hw.max_frame_age:
                self._fail(f"camera {cam!r} frame is {age * 1e3:.1f} ms old")
                raise StaleFrameError(f"camera {cam!r}: frame is {age * 1e3:.1f} ms old (max_frame_age {self.hw.max_frame_age * 1e3:.1f} ms); arms stopped, episode ended")
            frames[cam] = torch.from_numpy(np.ascontiguousarray(frame.rgb.transpose(2, 0, 1)))
            if cam == keys.EXTERIOR:
                if frame.depth is None or frame.depth.shape != (h, w):
                    raise ValueError(f"camera {cam!r} delivered depth {None if frame.depth is None else frame.depth.shape}; expected {(h, w)}")
                frames["depth"] = torch.from_numpy(np.asarray(frame.depth, dtype=np.float32)).unsqueeze(0)
            stamps.append(frame.host_time)
        frames["_stamps"] = np.array(stamps)
        self._frames = frames
        return frames

    def _read_tracker(self, refresh: bool) -> tuple[np.ndarray, bool]:
        """The tracker's report where the cameras would be read (``refresh``), else the held one.
        An invalid report holds the last valid value (zeros before the first)."""
        if refresh or self._tracked_value is None:
            value, valid = self.tracker.read()
            value = np.asarray(value, dtype=np.float64)
            if value.shape != (self.tracked_dim,):
                raise ValueError(
                    f"object tracker {type(self.tracker).__name__} reported shape {value.shape}; task "
                    f"{self.task.name!r} needs ({self.tracked_dim},) (its suite's tracked_layout)"
                )
            valid = bool(valid)
            if valid and not np.isfinite(value).all():
                raise ValueError(f"object tracker {type(self.tracker).__name__} reported a non-finite value flagged valid: {value.tolist()}")
            if not valid:
                value = self._tracked_value if self._tracked_value is not None else np.zeros(self.tracked_dim)
            self._tracked_value, self._tracked_valid = value, valid
        return self._tracked_value, self._tracked_valid

    def _observation(self, state: RobotState, render: bool, success: dict, safety: dict, diag: dict | None) -> TensorDict:
        q = state.joints()
        tcp = np.concatenate([
            np.concatenate([pos, tool_rotvec(quat)]) for pos, quat in (self.kin.tcp_pose(side, q[i]) for i, side in enumerate(ARMS))
        ])
        joint, instrument = q.reshape(12), state.instrument().reshape(4)
        frames = self._read_frames(render) if self._images else None
        f32 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)
        stage = min(self._stage, len(self.stages) - 1)
        text = self.instructions[stage]
        obs = {}
        if self._images:
            obs["image"] = {cam: frames[cam] for cam in keys.CAMERAS}
            obs["depth"] = {keys.EXTERIOR: frames["depth"]}
        obs.update({
            "state": f32(np.concatenate([joint, tcp, instrument])),
            "joint_pos": f32(joint),
            "tcp_pose": f32(tcp),
            "instrument": f32(instrument),
            "stage": torch.tensor(stage, dtype=torch.int64),
        })
        if self._tracked:
            value, valid = self._read_tracker(render)
            obs[keys.TRACKED[1]] = f32(value)
            obs[keys.TRACKED_VALID[1]] = torch.tensor([valid])
        if self.hw.diagnostics:
            now = self.clock()
            d = diag or {}
            hardware = {
                "applied_joints": f32(d.get("joints", q).reshape(12)),
                "applied_instrument": f32(d.get("instrument", state.instrument()).reshape(4)),
                "clamp": {f: torch.as_tensor(np.asarray(d.get("flags", {}).get(f, np.zeros(2, bool)), dtype=bool)) for f in (*TCP_FLAGS, *CLAMP_FLAGS)},
                "state_age": f32([now - state.host_time]),
                "lateness": f32([d.get("lateness", 0.0)]),
                "overruns": torch.tensor([self.pacer.overruns], dtype=torch.int64),
                "retries": torch.tensor([self.retries], dtype=torch.int64),
                "host_time": torch.tensor([now], dtype=torch.float64),
            }
            if self._images:
                stamps = frames["_stamps"]
                hardware["frame_age"] = f32(now - stamps)
                hardware["camera_skew"] = f32([float(stamps.max() - stamps.min())])
        out = {
            keys.OBSERVATION: obs,
            keys.INSTRUCTION: text,
            keys.SUCCESS: {s: torch.tensor([bool(success.get(s, False))]) for s in self.stages},
            keys.SAFETY: {f: torch.tensor([bool(safety.get(f, False))]) for f in SAFETY_FLAGS},
            keys.RENDER: torch.tensor(True),
        }
        if self.hw.diagnostics:
            out[keys.HARDWARE] = hardware
        return TensorDict(out, batch_size=[], device=self.device)

    # -- episode -------------------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self.estop.check()
        self.watchdog.disarm()
        self._ensure_connected()
        if self.on_reset is not None:
            self.on_reset()
        self._home()
        self._stage, self._steps, self._ended = 0, 0, False
        state = self._read_state()
        self._check_age(state)
        self.filter.reset(instrument=state.instrument())
        self._jaw_target = np.full(2, self.hw.home_instrument)
        if self._tracked:
            self._tracked_value = None
            self.tracker.reset()
        out = self._observation(state, True, {}, {}, None)
        out.update(self.full_done_spec.zero())
        self.pacer.restart()
        self.watchdog.arm()
        return out

    def _home(self) -> None:
        """Move both arms to the home configuration through the safety filter, paced."""
        home = np.stack([self.kin.home(side) for side in ARMS])
        jaws = np.full((2, 2), self.hw.home_instrument)
        state = self._read_state()
        self.filter.reset(instrument=state.instrument())
        self.pacer.restart()
        start = self.clock()
        while True:
            self._check_age(state)
            close = np.abs(state.joints() - home).max() < self.hw.home_tolerance
            jaws_close = np.abs(state.instrument() - jaws).max() < 0.05
            if close and jaws_close:
                return
            if self.clock() - start > self.hw.home_timeout:
                self._fail("homing timed out")
                raise RuntimeError(
                    f"reset: home not reached within {self.hw.home_timeout} s (max joint error "
                    f"{np.abs(state.joints() - home).max():.4f} rad); arms stopped"
                )
            result = self.filter.filter(home, jaws, state.joints(), state.instrument())
            if self.hw.pace:
                self.pacer.wait()
            self.estop.check()
            self._send(result.joints, result.instrument)
            state = self._read_state()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.estop.check()
        if self._ended:
            raise RuntimeError("HardwareDualArmEnv: the episode has ended (time limit, success or a fault); call reset()")
        action = tensordict.get(keys.ACTION)
        if not isinstance(action, torch.Tensor) or tuple(action.shape) != (14,):
            raise ValueError(f"HardwareDualArmEnv: the action must be a tensor of shape (14,), got {tuple(getattr(action, 'shape', ())) or type(action).__name__}")
        a = action.detach().cpu().double().numpy()
        if not np.isfinite(a).all():
            raise NonFiniteCommand(f"HardwareDualArmEnv: non-finite action {a.tolist()} rejected; nothing was sent")
        state = self._read_state()
        self._check_age(state)
        q_meas = state.joints()
        q_cmd, jaw_cmd = np.zeros((2, 6)), np.zeros((2, 2))
        tcp_flags = {f: np.zeros(2, dtype=bool) for f in TCP_FLAGS}
        for i, side in enumerate(ARMS):
            seg = a[7 * i: 7 * i + 7]
            cur_pos, cur_quat = self.kin.tcp_pose(side, q_meas[i])
            target, flags = shape_tcp_command(self.scene_cfg, seg[0:3], seg[3:6], seg[6], cur_pos, cur_quat, float(self._jaw_target[i]))
            for k, v in flags.items():
                tcp_flags[f"tcp_{k}"][i] = v
            q = self.kin.ik(side, q_meas[i], target["pos"], target["quat"])
            q_cmd[i] = q if np.isfinite(q).all() else q_meas[i]  # an IK failure holds the arm
            jaw_cmd[i] = target["jaw"]
        result = self.filter.filter(q_cmd, jaw_cmd, q_meas, state.instrument())
        lateness = self.pacer.wait() if self.hw.pace else 0.0
        self.estop.check()  # the watchdog may have tripped while waiting
        self._send(result.joints, result.instrument)
        self._jaw_target = result.instrument.mean(-1)
        self._steps += 1
        state = self._read_state()
        render = tensordict.get(keys.RENDER, None)
        success = {s: False for s in self.stages}
        if self.success_fn is not None:
            reported = self.success_fn(self, state)
            for i, s in enumerate(self.stages):
                success[s] = bool(reported.get(s, False)) and i <= self._stage
            if success[self.stages[min(self._stage, len(self.stages) - 1)]] and self._stage < len(self.stages) - 1:
                self._stage += 1
        terminated = bool(success[self.stages[-1]])
        truncated = not terminated and self._steps >= self.max_steps
        flags = {**tcp_flags, **result.flags}
        safety = {
            "workspace": bool(flags["tcp_workspace"].any() or flags["workspace"].any()),
            "velocity": bool(flags["tcp_velocity"].any() or flags["velocity"].any() or flags["acceleration"].any() or flags["joint_limit"].any()),
            "jaw": bool(flags["tcp_jaw"].any() or flags["instrument"].any()),
        }
        diag = {"joints": result.joints, "instrument": result.instrument, "flags": flags, "lateness": lateness}
        out = self._observation(state, render is None or bool(render) or terminated or truncated, success, safety, diag)
        out.set(keys.REWARD, torch.tensor([float(terminated)]))
        out.set(keys.TERMINATED, torch.tensor([terminated]))
        out.set(keys.TRUNCATED, torch.tensor([truncated]))
        out.set(keys.DONE, torch.tensor([terminated or truncated]))
        if terminated or truncated:
            self._ended = True
            self.watchdog.disarm()
        return out

    def _set_seed(self, seed: int | None) -> None:  # the robot has no seed; kept for the API
        return None

    # -- safety API ----------------------------------------------------------------------------------
    def end_episode(self) -> None:
        """End the episode here, before its time limit or success (a recorder or a rollout of
        fewer steps): the arms keep their last command and the watchdog stands down until the
        next ``reset()``, as at a done step. Without it the watchdog would take the pause after
        the last step (writing the episode, an operator's break) for a lost link and latch the
        e-stop."""
        self._ended = True
        self.watchdog.disarm()

    def emergency_stop(self, reason: str = "operator") -> None:
        """Stop the arms now and latch the e-stop."""
        self._ended = True
        self.watchdog.disarm()
        self.estop.engage(reason)

    def reset_estop(self) -> None:
        """Clear a latched e-stop (the next ``reset()`` homes the arms)."""
        self.estop.reset()
        self._ended = True

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.watchdog.close()
        try:
            if self.driver.connected:
                self.driver.stop()
        finally:
            try:
                self.driver.disconnect()
            finally:
                self.kin.close()
                for cam in self.cameras.values():
                    cam.close()
                if self.tracker is not None:
                    self.tracker.close()
                for thing in self.owned:
                    thing.stop()
                self.owned.clear()
                super().close(raise_if_closed=raise_if_closed)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close(raise_if_closed=False)

    _stage = 0
    _steps = 0
