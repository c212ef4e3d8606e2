"""The one safety filter in front of every hardware backend.

Every joint/instrument command passes :meth:`SafetyFilter.filter` before a driver sees it, in
this order:

1. **non-finite** commands raise :class:`NonFiniteCommand` (never passed through, never
   "repaired");
2. **joint limits**: clamp to ``[joint_lower, joint_upper]`` (a measured state outside them
   may only move back inside);
3. **velocity**: the per-step change against the *measured* joints is at most
   ``max_joint_velocity * dt``; then **acceleration**: the commanded joint velocity changes by
   at most ``max_joint_acceleration * dt`` from the previous cycle's commanded velocity;
4. **workspace**: the TCP of the command stays inside the Cartesian box; within
   ``soft_margin`` of a face the outward step is at most half the remaining distance (the TCP
   approaches a face geometrically and never crosses it); the joint step is scaled back along
   its own direction until the TCP satisfies this (step 0 -- holding the measured pose --
   always does);
5. **instrument**: jaw targets clamped to ``[instrument_low, instrument_high]`` and their rate
   to ``max_instrument_speed`` against the previous jaw target.

A later stage wins where two disagree (a workspace stop may decelerate faster than the
acceleration limit; a joint limit beats both), and every clamp is flagged per arm. The result
carries the command actually sent.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tdhd_rl.envs.hardware.kinematics import ArmKinematics
from tdhd_rl.envs.platform import ARMS, JAW_LIMIT

__all__ = ["CLAMP_FLAGS", "FilterResult", "NonFiniteCommand", "SafetyFilter", "SafetyLimits"]

CLAMP_FLAGS = ("joint_limit", "velocity", "acceleration", "workspace", "instrument")
_FRACTIONS = np.linspace(1.0, 0.0, 33)  # joint-step scalings tried by the workspace stage


class NonFiniteCommand(ValueError):
    """A command with NaN or inf: rejected before anything reaches a driver."""


@dataclass
class SafetyLimits:
    """Limits the filter enforces; every value must be set for the real platform (README)."""

    joint_lower: tuple | None = None  #: (6,) [rad]; ``None``: the URDF's limits
    joint_upper: tuple | None = None
    joint_margin: float = 0.02  #: [rad] kept inside the URDF limits when those are used
    max_joint_velocity: float | tuple = 1.0  #: [rad/s], scalar or per joint
    max_joint_acceleration: float | tuple = 10.0  #: [rad/s^2], scalar or per joint
    workspace_low: tuple = (-0.12, -0.12, 0.021)  #: TCP box [m] (world frame)
    workspace_high: tuple = (0.12, 0.12, 0.20)
    soft_margin: float = 0.01  #: [m] band inside each face where outward motion slows
    instrument_low: float = 0.0  #: jaw range [rad]
    instrument_high: float = JAW_LIMIT
    max_instrument_speed: float = 4.0  #: [rad/s]

    def __post_init__(self) -> None:
        for name in ("max_joint_velocity", "max_joint_acceleration"):
            v = np.broadcast_to(np.asarray(getattr(self, name), dtype=float), (6,))
            if not (np.isfinite(v).all() and (v > 0).all()):
                raise ValueError(f"SafetyLimits.{name} must be finite and > 0 (per joint), got {getattr(self, name)!r}")
        low, high = np.asarray(self.workspace_low, float), np.asarray(self.workspace_high, float)
        if low.shape != (3,) or high.shape != (3,) or not (low < high).all():
            raise ValueError(f"SafetyLimits: workspace box needs low < high on x, y, z, got {self.workspace_low!r} {self.workspace_high!r}")
        if not 0 <= self.soft_margin < float((high - low).min()) / 2:
            raise ValueError(f"SafetyLimits.soft_margin must be in [0, half the box's smallest side), got {self.soft_margin!r}")
        if not 0 <= self.instrument_low < self.instrument_high <= JAW_LIMIT:
            raise ValueError(f"SafetyLimits: instrument range must satisfy 0 <= low < high <= {JAW_LIMIT}, got {self.instrument_low!r} {self.instrument_high!r}")
        if not self.max_instrument_speed > 0:
            raise ValueError(f"SafetyLimits.max_instrument_speed must be > 0, got {self.max_instrument_speed!r}")
        if not 0 <= self.joint_margin < 0.5:
            raise ValueError(f"SafetyLimits.joint_margin must be in [0, 0.5) rad, got {self.joint_margin!r}")


@dataclass
class FilterResult:
    joints: np.ndarray  #: (2, 6) joint targets sent [rad]
    instrument: np.ndarray  #: (2, 2) jaw targets sent [rad]
    flags: dict = field(default_factory=dict)  #: flag -> (2,) bool per arm
    tcp: np.ndarray | None = None  #: (2, 3) TCP of the command [m]

    def any(self, flag: str) -> bool:
        return bool(self.flags[flag].any())


class SafetyFilter:
    """Stateful (it remembers the previous command's velocity and jaw targets) filter of
    joint/instrument commands against the measured state. Call :meth:`reset` after a stop.

    Args:
        limits: :class:`SafetyLimits`.
        kinematics: the arm model (TCP of a command for the workspace stage).
        dt: control period [s].
    """

    def __init__(self, limits: SafetyLimits | None = None, kinematics: ArmKinematics | None = None, *, dt: float = 1 / 30):
        if not dt > 0:
            raise ValueError(f"SafetyFilter: dt must be > 0, got {dt!r}")
        self.limits = limits or SafetyLimits()
        self.kin = kinematics or ArmKinematics()
        self.dt = float(dt)
        lim = self.limits
        if lim.joint_lower is None:
            self.lower = self.kin.lower + lim.joint_margin
            self.upper = self.kin.upper - lim.joint_margin
        else:
            self.lower = np.asarray(lim.joint_lower, dtype=float).reshape(6)
            self.upper = np.asarray(lim.joint_upper, dtype=float).reshape(6)
            if not (self.lower < self.upper).all():
                raise ValueError(f"SafetyLimits: joint_lower must be < joint_upper, got {lim.joint_lower!r} {lim.joint_upper!r}")
        self.vmax = np.broadcast_to(np.asarray(lim.max_joint_velocity, dtype=float), (6,)).copy()
        self.amax = np.broadcast_to(np.asarray(lim.max_joint_acceleration, dtype=float), (6,)).copy()
        self.box_low = np.asarray(lim.workspace_low, dtype=float)
        self.box_high = np.asarray(lim.workspace_high, dtype=float)
        self.reset()

    def reset(self, instrument: np.ndarray | None = None) -> None:
        """Forget the previous command: zero commanded velocity; jaw rate limited from
        ``instrument`` (2, 2) (default: unconstrained on the first command)."""
        self._v_prev = np.zeros((2, 6))
        self._jaw_prev = None if instrument is None else np.asarray(instrument, dtype=float).reshape(2, 2).copy()

    def filter(self, joints, instrument, measured_joints, measured_instrument=None) -> FilterResult:
        """Filter a command. ``joints`` (2, 6) and ``instrument`` (2, 2) are the wish;
        ``measured_joints`` (2, 6) the state just read."""
        q_cmd = np.asarray(joints, dtype=float)
        jaw_cmd = np.asarray(instrument, dtype=float)
        if q_cmd.shape != (2, 6) or jaw_cmd.shape != (2, 2):
            raise ValueError(f"SafetyFilter: expected joints (2, 6) and instrument (2, 2), got {q_cmd.shape} and {jaw_cmd.shape}")
        if not (np.isfinite(q_cmd).all() and np.isfinite(jaw_cmd).all()):
            raise NonFiniteCommand(f"non-finite command rejected: joints {q_cmd.tolist()}, instrument {jaw_cmd.tolist()}")
        q_meas = np.asarray(measured_joints, dtype=float).reshape(2, 6)
        if not np.isfinite(q_meas).all():
            raise NonFiniteCommand(f"non-finite measured joints {q_meas.tolist()}: refusing to command from them")
        flags = {f: np.zeros(2, dtype=bool) for f in CLAMP_FLAGS}
        dt = self.dt
        # a measured state outside the limits may only move back inside
        lo, hi = np.minimum(self.lower, q_meas), np.maximum(self.upper, q_meas)
        q = np.clip(q_cmd, lo, hi)
        flags["joint_limit"] = (q != q_cmd).any(-1)
        v = (q - q_meas) / dt
        v1 = np.clip(v, -self.vmax, self.vmax)
        flags["velocity"] = (v1 != v).any(-1)
        dv = self.amax * dt
        v2 = np.clip(v1, self._v_prev - dv, self._v_prev + dv)
        flags["acceleration"] = (v2 != v1).any(-1)
        q = np.clip(q_meas + v2 * dt, lo, hi)
        flags["joint_limit"] |= (q != q_meas + v2 * dt).any(-1)
        tcp = np.zeros((2, 3))
        for i, side in enumerate(ARMS):
            q[i], tcp[i], clamped = self._workspace(side, q_meas[i], q[i])
            flags["workspace"][i] = clamped
        self._v_prev = (q - q_meas) / dt
        jaw = np.clip(jaw_cmd, self.limits.instrument_low, self.limits.instrument_high)
        if self._jaw_prev is not None:
            step = self.limits.max_instrument_speed * dt
            jaw = np.clip(jaw, self._jaw_prev - step, self._jaw_prev + step)
        flags["instrument"] = (jaw != jaw_cmd).any(-1)
        self._jaw_prev = jaw.copy()
        return FilterResult(joints=q, instrument=jaw, flags=flags, tcp=tcp)

    # -- workspace -------------------------------------------------------------------------------
    def allowed(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Whether TCP moves ``x -> y`` ([..., 3] each) satisfy the box with its soft margin."""
        low, high, m = self.box_low, self.box_high, self.limits.soft_margin
        viol_x = np.maximum(low - x, 0) + np.maximum(x - high, 0)
        viol_y = np.maximum(low - y, 0) + np.maximum(y - high, 0)
        inside_x = (viol_x == 0)
        # outside already: only moves that do not make any axis worse
        ok_outside = (viol_y <= viol_x + 1e-12)
        # inside: stay inside; in the band, outward step <= half the remaining distance
        up = (y > high - m) & (y > x)
        down = (y < low + m) & (y < x)
        ok_inside = (viol_y == 0) & (~up | (y - x <= 0.5 * (high - x))) & (~down | (x - y <= 0.5 * (x - low)))
        return np.where(inside_x, ok_inside, ok_outside).all(-1)

    def _workspace(self, side: str, q_meas: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        ends, _ = self.kin.fk(side, np.stack([q, q_meas]))
        if self.allowed(ends[1], ends[0]):  # the usual case: the whole step is fine
            return q, ends[0], False
        candidates = q_meas + _FRACTIONS[:, None] * (q - q_meas)  # fraction 1 first, 0 last
        tcp, _ = self.kin.fk(side, candidates)
        ok = self.allowed(ends[1], tcp)
        ok[-1] = True  # holding the measured pose never makes anything worse
        k = int(np.argmax(ok))
        return candidates[k], tcp[k], k != 0
