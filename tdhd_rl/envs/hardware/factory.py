"""``make_hardware_env``: the hardware env from its Hydra config (``conf/env/hardware.yaml``)."""
from __future__ import annotations

from typing import Any

import numpy as np

from tdhd_rl.envs.hardware.env import HardwareConfig, HardwareDualArmEnv
from tdhd_rl.envs.hardware.runtime import FaultInjectingDriver
from tdhd_rl.envs.hardware.safety import SafetyLimits
from tdhd_rl.envs.hardware.sim import SimArms, SimDriver

__all__ = ["BACKENDS", "SimTaskSuccess", "make_hardware_env"]

BACKENDS = ("realman", "emulator", "sim")


class SimTaskSuccess:
    """The task's success predicates read from the simulated scene (sim / emulator backends):
    what an operator or a perception module reports on the robot.

    Args:
        sim: the simulated arms (their scene is the suite's).
        suite: the :class:`~tdhd_rl.envs.tasks.suite.Suite` (or its name in ``SUITES``).
    """

    def __init__(self, sim: SimArms, suite):
        from tdhd_rl.envs.tasks import SUITES

        if isinstance(suite, str):
            if suite not in SUITES:
                raise ValueError(f"SimTaskSuccess: unknown suite {suite!r}; choose one of {sorted(SUITES)}")
            suite = SUITES[suite]
        self.sim = sim
        self.suite = suite
        self.reference = None

    def reset(self) -> None:
        with self.sim.lock:
            self.reference = self.suite.frame(self.sim.scene)

    def __call__(self, env, state) -> dict:
        with self.sim.lock:
            return {s: bool(self.suite.stage_success(s, self.sim.scene, self.reference)) for s in env.stages}


def _sim_arms(task: str, image_size, seed):
    """Simulated arms for ``task``, the reset hook that re-places the objects (and settles
    them, as the simulated env does), the success predicates and the suite."""
    from tdhd_rl.envs.platform import ARMS
    from tdhd_rl.envs.surgical_env import Randomization
    from tdhd_rl.envs.tasks import SUITES, TASKS

    suite = SUITES[TASKS[task].suite]
    scene = suite.make_scene(image_size=image_size)
    sim = SimArms(scene)
    success = SimTaskSuccess(sim, suite)
    rng = np.random.default_rng(seed)

    r = Randomization()  # the simulated envs' evaluation randomization

    def place() -> None:
        with sim.lock:
            # the suite's placement with this backend's own generator; unlike the simulated env
            # it draws no expert style and no per-trial properties (the scene keeps its own)
            xy = rng.uniform(-r.phantom_xy, r.phantom_xy, 2)
            suite.place(scene, rng, r, phantom_xy=xy)
            for _ in range(10):
                scene.step_physics()
            for side in ARMS:
                sim.hold(side)
        success.reset()

    return sim, place, success, suite


def make_hardware_env(
    backend: str = "emulator",
    name: str = "needle",
    *,
    observation: str | None = None,
    image_size=(64, 64),
    addresses: dict | None = None,
    sdk: dict | None = None,
    hardware: dict | None = None,
    limits: dict | None = None,
    cameras: dict | None = None,
    tracker: dict | None = None,
    object_tracker=None,
    faults: dict | None = None,
    seed: int | None = 0,
    **unknown: Any,
) -> HardwareDualArmEnv:
    """Build the hardware env.

    Args:
        backend: ``"realman"`` (the robot, through RealMan's SDK at ``addresses``),
            ``"emulator"`` (the same SDK against the loopback controller emulator, over the
            simulated arms, in real time) or ``"sim"`` (:class:`SimDriver`, lockstep).
        name: the task (stages, instructions, time limit), a key of ``TASKS``.
        observation: ``"image"``, ``"state"`` or ``"image+state"`` (``HardwareConfig.observation``;
            None: ``hardware["observation"]``, default ``"image"``).
        image_size: (height, width) every camera must deliver.
        addresses: ``{"left": [ip, port], "right": [ip, port]}`` (``realman``).
        sdk: ``RealManDriver`` options (``timeout_ms``, ``follow``).
        hardware: :class:`HardwareConfig` fields.
        limits: :class:`SafetyLimits` fields.
        cameras: ``{camera: CameraSource}`` (Hydra-instantiated); ``None`` uses the simulated
            views, for ``emulator`` and ``sim`` only.
        tracker: :class:`~tdhd_rl.envs.tracking.Tracker` fields of the simulated object tracker
            (``emulator``, ``sim``; state modes).
        object_tracker: an :class:`~tdhd_rl.envs.hardware.tracker.ObjectTracker`
            (Hydra-instantiated), needed by ``realman`` in the state modes; ``None`` uses the
            simulated tracker (:class:`~tdhd_rl.envs.hardware.tracker.SimObjectTracker`),
            for ``emulator`` and ``sim`` only.
        faults: :class:`FaultInjectingDriver` options wrapped around the backend.
        seed: placement of the simulated objects at each reset (``emulator``, ``sim``).
    """
    if unknown:
        raise ValueError(f"make_hardware_env: unknown options {sorted(unknown)}")
    if backend not in BACKENDS:
        raise ValueError(f"make_hardware_env: unknown backend {backend!r}; choose one of {BACKENDS}")
    size = tuple(int(v) for v in image_size)
    hw = {"task": name, "image_size": size, **dict(hardware or {})}
    if observation is not None:
        hw["observation"] = observation
    if backend == "sim":
        hw.setdefault("pace", False)
    hw_config, safety = HardwareConfig(**hw), SafetyLimits(**dict(limits or {}))  # validated before any work
    from tdhd_rl.observation import mode_parts
    from tdhd_rl.envs.tracking import Tracker

    images, tracked = mode_parts(hw_config.observation, name="make_hardware_env observation")
    try:
        tracker_config = Tracker(**dict(tracker or {}))
    except TypeError as err:
        raise ValueError(f"make_hardware_env: bad tracker options {dict(tracker or {})!r}: {err}") from None
    owned, on_reset, sim, success = [], None, None, None
    if backend == "realman":
        from tdhd_rl.envs.hardware.realman import RealManDriver

        if not addresses or set(addresses) != {"left", "right"}:
            raise ValueError(f"make_hardware_env(backend='realman'): addresses must give 'left' and 'right' [ip, port], got {addresses!r}")
        if cameras is None and images:
            raise ValueError(
                "make_hardware_env(backend='realman'): set env.cameras to your camera sources "
                "({exterior: {_target_: ...}, left_wrist: ..., right_wrist: ...}; tdhd_rl.envs.hardware.CameraSource)"
            )
        if object_tracker is None and tracked:
            raise ValueError(
                f"make_hardware_env(backend='realman', observation={hw_config.observation!r}): set env.object_tracker "
                f"to your tracker ({{_target_: ...}}; tdhd_rl.envs.hardware.ObjectTracker)"
            )
        driver = RealManDriver(left=tuple(addresses["left"]), right=tuple(addresses["right"]), **dict(sdk or {}))
    else:
        sim, on_reset, success, suite = _sim_arms(name, size, seed)
        if object_tracker is None and tracked:
            from tdhd_rl.envs.hardware.tracker import SimObjectTracker

            object_tracker = SimObjectTracker(sim, suite, tracker_config, seed=seed)
        if backend == "sim":
            driver = SimDriver(sim)
        else:
            from tdhd_rl.envs.hardware.emulator import DualRealManEmulator
            from tdhd_rl.envs.hardware.realman import RealManDriver

            emulator = DualRealManEmulator(sim, realtime=True).start()
            owned.append(emulator)
            driver = RealManDriver(**emulator.addresses(), **dict(sdk or {}))
    if faults:
        driver = FaultInjectingDriver(driver, **dict(faults))
    if cameras is None and images:
        from tdhd_rl.envs.hardware import make_sim_cameras

        cameras = make_sim_cameras(sim)
    env = HardwareDualArmEnv(driver, dict(cameras or {}), tracker=object_tracker if tracked else None, config=hw_config,
                             limits=safety, on_reset=on_reset, success_fn=success)
    env.owned.extend(owned)
    return env
