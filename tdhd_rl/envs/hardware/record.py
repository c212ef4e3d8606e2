"""Teleoperation and recording of real episodes in the simulated demos' HDF5 layout.

A :class:`TeleopDevice` turns an operator's input into the env's 14-D action (absolute TCP
targets and jaw openings, :data:`tdhd_rl.envs.ACTION_LAYOUT`); :func:`record_episode` runs one
episode of the hardware env under a device and writes it with
:func:`tdhd_rl.data.hdf5.write_episode` (attribute ``sim`` False), so teleoperated data trains
exactly like the simulated demonstrations. Beside ``/action`` (what the operator commanded) the
file keeps what the safety layer sent and why: ``/hardware/applied_joints``,
``/hardware/applied_instrument``, ``/hardware/clamp/<flag>``, ``/hardware/state_age``,
``/hardware/camera_skew``, and host-monotonic ``/timestamps``.

:class:`KeyboardTeleop` reads single keys from a text stream (a terminal in raw mode, or any
file descriptor); a haptic device (the paper's Geomagic Touch) or a spacemouse implements
:class:`TeleopDevice` the same way.
"""
from __future__ import annotations

import abc
import json
import os
import select
from pathlib import Path
from typing import ClassVar

import numpy as np
import torch
from tensordict import TensorDictBase

from tdhd_rl import keys
from tdhd_rl.data.hdf5 import episode_from_rollout, write_episode
from tdhd_rl.envs.geometry import (
    quat_from_rotvec,
    quat_mul,
    tool_quat,
    tool_rotvec,
)
from tdhd_rl.envs.platform import JAW_LIMIT

__all__ = ["KeyboardTeleop", "TeleopDevice", "TeleopPolicy", "record_episode"]


class TeleopDevice(abc.ABC):
    """An operator input device: :meth:`action` maps the current observation to a 14-D action."""

    @abc.abstractmethod
    def action(self, tensordict: TensorDictBase) -> np.ndarray:
        """The 14-D action for this control step (float64)."""

    def reset(self, tensordict: TensorDictBase) -> None:
        """Called at the start of an episode with the first observation."""


class KeyboardTeleop(TeleopDevice):
    """Incremental TCP teleoperation from single key presses, read without blocking from a
    file descriptor (``sys.stdin`` in raw mode, or a pipe in tests).

    Keys: ``1`` / ``2`` select the left / right arm; ``a d`` -x +x, ``s w`` -y +y, ``f r`` -z +z
    (``step`` metres per press); ``j l`` yaw -/+ (``angle_step`` rad); ``o`` / ``c`` open /
    close the jaws by ``jaw_step``. The targets start at the measured TCP poses.
    """

    KEYS: ClassVar[dict] = {"a": (0, -1), "d": (0, 1), "s": (1, -1), "w": (1, 1), "f": (2, -1), "r": (2, 1)}

    def __init__(self, fd: int | None = None, *, step: float = 0.002, angle_step: float = 0.05, jaw_step: float = 0.1):
        self.fd = 0 if fd is None else int(fd)
        if not (step > 0 and angle_step > 0 and jaw_step > 0):
            raise ValueError(f"KeyboardTeleop: steps must be > 0, got {step!r}, {angle_step!r}, {jaw_step!r}")
        self.step, self.angle_step, self.jaw_step = float(step), float(angle_step), float(jaw_step)
        self.arm = 0
        self.target = None
        self.pressed = 0

    def reset(self, tensordict: TensorDictBase) -> None:
        obs = tensordict[keys.OBSERVATION]
        tcp = obs["tcp_pose"].double().numpy()
        jaw = obs["instrument"].double().numpy()
        self.target = np.concatenate([tcp[0:6], [jaw[0:2].mean()], tcp[6:12], [jaw[2:4].mean()]])

    def _keys(self) -> str:
        out = ""
        while select.select([self.fd], [], [], 0)[0]:
            chunk = os.read(self.fd, 64)
            if not chunk:
                break
            out += chunk.decode(errors="ignore")
        return out

    def action(self, tensordict: TensorDictBase) -> np.ndarray:
        if self.target is None:
            self.reset(tensordict)
        for key in self._keys():
            self.pressed += 1
            base = 7 * self.arm
            if key in "12":
                self.arm = int(key) - 1
            elif key in self.KEYS:
                axis, sign = self.KEYS[key]
                self.target[base + axis] += sign * self.step
            elif key in "jl":
                yaw = quat_from_rotvec(np.array([0.0, 0.0, self.angle_step * (1 if key == "l" else -1)]))
                self.target[base + 3: base + 6] = tool_rotvec(quat_mul(yaw, tool_quat(self.target[base + 3: base + 6])))
            elif key in "oc":
                self.target[base + 6] = float(np.clip(self.target[base + 6] + (self.jaw_step if key == "o" else -self.jaw_step), 0.0, JAW_LIMIT))
        return self.target.copy()


class TeleopPolicy:
    """A device as a policy for ``env.rollout``: writes ``"action"`` from :meth:`TeleopDevice.action`."""

    def __init__(self, device: TeleopDevice):
        self.device = device
        self._started = False

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self._started:
            self.device.reset(tensordict)
            self._started = True
        tensordict.set(keys.ACTION, torch.as_tensor(self.device.action(tensordict), dtype=torch.float32))
        return tensordict


def record_episode(env, device: TeleopDevice, path: str | Path, *, max_steps: int | None = None, attrs: dict | None = None) -> Path:
    """Run one episode of ``env`` (a :class:`HardwareDualArmEnv` with diagnostics) under
    ``device`` and write it atomically to ``path``. Returns the path."""
    steps = int(max_steps or env.max_steps)
    try:
        rollout = env.rollout(steps, TeleopPolicy(device), break_when_any_done=True)
    finally:
        env.end_episode()  # max_steps may stop it short of done: the watchdog stands down
    episode = episode_from_rollout(rollout, env.stages)
    hw = rollout.get(("next", "hardware"), None)
    if hw is None:
        raise ValueError("record_episode: the env output has no ('hardware', ...) diagnostics (HardwareConfig.diagnostics=False)")
    extras = {
        "hardware/applied_joints": hw["applied_joints"].numpy().astype(np.float32),
        "hardware/applied_instrument": hw["applied_instrument"].numpy().astype(np.float32),
        "hardware/state_age": hw["state_age"].numpy()[:, 0].astype(np.float32),
        "hardware/host_time": hw["host_time"].numpy()[:, 0],
    }
    if "camera_skew" in hw.keys():  # (no camera is read in the state observation mode)
        extras["hardware/camera_skew"] = hw["camera_skew"].numpy()[:, 0].astype(np.float32)
    for flag, values in hw["clamp"].items():
        extras[f"hardware/clamp/{flag}"] = values.numpy().astype(bool)
    episode["extras"] = extras
    episode["timestamps"] = rollout["hardware", "host_time"].numpy()[:, 0] if ("hardware", "host_time") in rollout.keys(True) else None
    meta = {"task": env.task.name, "suite": env.task.suite, "split": "train", "seed": -1, "episode": 0,
            "instruction": env.instructions[0], "stages": list(env.stages), "sim": False, **(attrs or {})}
    if episode.get("tracked") is not None:
        from tdhd_rl.envs.tasks import SUITES

        meta.setdefault("tracked_layout", json.dumps([list(e) for e in SUITES[env.task.suite].tracked_layout]))
    return write_episode(path, episode, attrs=meta, fps=env.hw.control_hz)
