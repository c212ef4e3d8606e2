"""Object trackers of the hardware env's ``state`` observation modes: where
``("observation", "tracked")`` comes from on the robot.

:class:`ObjectTracker` is the interface: ``reset()`` at the start of an episode (the tracker
acquires the objects) and ``read() -> (report [D], valid)``, called where the cameras would be
read (reset, the steps the chunk executor renders, an episode's end). The report follows the
task's suite layout (:attr:`~tdhd_rl.envs.tasks.suite.Suite.tracked_layout`, world frame,
metres). :class:`SimObjectTracker` reads the simulated scene (``sim`` and ``emulator``
backends) through the same tracker model as the simulated env
(:class:`~tdhd_rl.envs.tracking.TrackerModel`: noise, dropout, latency in control periods); a
real tracker (an instrument and target tracking system, a perception module) implements
:class:`ObjectTracker` and is given through ``env.object_tracker._target_``.
"""
from __future__ import annotations

import abc

import numpy as np

from tdhd_rl.envs.tracking import Tracker, TrackerModel, tracker_rng

__all__ = ["ObjectTracker", "SimObjectTracker"]


class ObjectTracker(abc.ABC):
    """A source of the tracked object state.

    Attributes:
        layout: ``((name, size), ...)`` of the report (the suite's ``tracked_layout``).
    """

    layout: tuple[tuple[str, int], ...] = ()

    @property
    def dim(self) -> int:
        """D, the size of a report."""
        return sum(int(n) for _, n in self.layout)

    def reset(self) -> None:
        """The episode starts (after homing): acquire the objects. Nothing by default."""

    @abc.abstractmethod
    def read(self) -> tuple[np.ndarray, bool]:
        """The newest report: ``(float [D] in the world frame [m], valid)``; ``valid`` False when
        the tracker has lost the objects (the env then holds its last report)."""

    def close(self) -> None:  # pragma: no cover - nothing to release by default
        pass


class SimObjectTracker(ObjectTracker):
    """The simulated scene's objects through the tracker model: each :meth:`read` is one
    refresh (noise, dropout), showing the objects as they were ``config.latency`` control
    periods earlier (it records a measurement after every ``sim.step()`` when there is a latency).

    Args:
        sim: the simulated arms (:class:`~tdhd_rl.envs.hardware.sim.SimArms`; its scene is the
            suite's).
        suite: the :class:`~tdhd_rl.envs.tasks.suite.Suite` (or its name in ``SUITES``).
        config: :class:`~tdhd_rl.envs.tracking.Tracker` (or a dict of its fields).
        seed: seed of the noise and the dropouts.
    """

    def __init__(self, sim, suite, config: Tracker | dict | None = None, *, seed: int | None = None):
        from tdhd_rl.envs.tasks import SUITES

        if isinstance(suite, str):
            if suite not in SUITES:
                raise ValueError(f"SimObjectTracker: unknown suite {suite!r}; choose one of {sorted(SUITES)}")
            suite = SUITES[suite]
        if config is None or isinstance(config, Tracker):
            config = config or Tracker()
        else:
            try:
                config = Tracker(**dict(config))
            except TypeError as err:
                raise ValueError(f"SimObjectTracker: bad Tracker options {dict(config)!r}: {err}") from None
        self.sim, self.suite, self.config = sim, suite, config
        self.layout = tuple(suite.tracked_layout)
        self.model = TrackerModel(config, measure=self._measure, report=suite.tracked_state, rng=tracker_rng(seed))
        sim.on_step.append(self.model.record)  # (called under the sim's lock)

    def _measure(self):
        with self.sim.lock:
            return self.suite.tracked_measure(self.sim.scene)

    def reset(self) -> None:
        with self.sim.lock:
            self.model.reset()

    def read(self) -> tuple[np.ndarray, bool]:
        with self.sim.lock:
            value, valid = self.model.refresh()
        return value.copy(), valid

    def close(self) -> None:
        if self.model.record in self.sim.on_step:
            self.sim.on_step.remove(self.model.record)
