"""The tracker model of the ``state`` observation modes: what an instrument and target tracking
system reports about the task's objects, from the simulator's true state.

A suite names the points a tracker measures and how its report is built from them
(:meth:`~tdhd_rl.envs.tasks.suite.Suite.tracked_measure`,
:meth:`~tdhd_rl.envs.tasks.suite.Suite.tracked_state`, the layout
:attr:`~tdhd_rl.envs.tasks.suite.Suite.tracked_layout`); :class:`TrackerModel` turns the true
measurement into a report with the three imperfections of :class:`Tracker`:

- **noise**: every measured point gets independent Gaussian noise, ``sigma`` [m] per
  coordinate, at every refresh (a quantity derived from points, such as the tissue's lesion
  axis, inherits it; counts are exact);
- **dropout**: at each refresh, with probability ``dropout``, the tracker loses the objects: the
  report holds its last value and ``valid`` is False (the first refresh of an episode always
  reports: the tracker acquires the objects when the episode starts);
- **latency**: a refresh reports the objects as they were ``latency`` control steps earlier
  (from the episode's start while fewer steps have passed).

Between refreshes the report holds, as a camera frame does between renders. No simulator is
imported here: the model wraps a ``measure`` callable, so the simulated env and the hardware
env's simulated tracker (:class:`~tdhd_rl.envs.hardware.tracker.SimObjectTracker`) share it.

>>> import numpy as np
>>> truth = iter(np.arange(10.0))
>>> model = TrackerModel(Tracker(sigma=0.0, latency=2),
...                      measure=lambda: (np.full((1, 3), next(truth)), np.zeros(0)),
...                      report=lambda points, counts: points.reshape(-1))
>>> model.reset()                       # measures step 0
>>> for _ in range(3):
...     model.record()                  # after each control step: steps 1, 2, 3
>>> model.refresh()                     # step 3 shows step 1
(array([1., 1., 1.]), True)
"""
from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass
from numbers import Integral

import numpy as np

__all__ = ["Tracker", "TrackerModel", "layout_slices", "tracker_rng"]

#: the tracker's own random stream beside its env's (the tracker never shifts the simulation's draws)
_TRACKER_STREAM = 0x747261636B


def tracker_rng(seed: int | None) -> np.random.Generator:
    """The tracker model's generator for an env (or backend) seeded with ``seed``: a stream of
    its own, so an episode's simulation is the same in every observation mode."""
    return np.random.default_rng(None if seed is None else [int(seed) % (1 << 63), _TRACKER_STREAM])


@dataclass
class Tracker:
    """The tracker model of the tracked object state (``observation="state"`` /
    ``"image+state"``); refreshed where the cameras would render."""

    sigma: float = 0.0005  #: [m] std of the Gaussian noise per coordinate of every measured point
    dropout: float = 0.0  #: probability per refresh that the report holds and is flagged invalid, in [0, 1)
    latency: int = 0  #: [control steps] a refresh reports the objects as they were this many steps ago

    def __post_init__(self) -> None:
        try:
            sigma, dropout = float(self.sigma), float(self.dropout)
        except (TypeError, ValueError):
            raise ValueError(f"Tracker: sigma and dropout must be numbers, got sigma={self.sigma!r}, dropout={self.dropout!r}.") from None
        if not sigma >= 0 or not np.isfinite(sigma):
            raise ValueError(f"Tracker: sigma must be a finite number >= 0 [m], got {self.sigma!r}.")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"Tracker: dropout must be a probability in [0, 1), got {self.dropout!r}.")
        if isinstance(self.latency, bool) or not isinstance(self.latency, Integral) or self.latency < 0:
            raise ValueError(f"Tracker: latency must be an integer >= 0 (control steps), got {self.latency!r}.")
        self.sigma, self.dropout, self.latency = sigma, dropout, int(self.latency)


def layout_slices(layout) -> dict[str, slice]:
    """``{name: slice}`` of a ``((name, size), ...)`` layout in the concatenated vector.

    >>> layout_slices((("midpoint", 3), ("tip", 3)))
    {'midpoint': slice(0, 3, None), 'tip': slice(3, 6, None)}
    """
    out, start = {}, 0
    for name, size in layout:
        out[name] = slice(start, start + int(size))
        start += int(size)
    return out


class TrackerModel:
    """A :class:`Tracker` over a true measurement.

    Args:
        config: the tracker's imperfections.
        measure: ``() -> (points [K, 3], counts [C])``: the true positions of the points the
            tracker sees (world frame, metres) and the exact counts it reports.
        report: ``(points, counts) -> [D]``: the report built from (noisy) points and counts.
        rng: the generator of the noise and the dropouts (settable: :attr:`rng`).
    """

    def __init__(self, config: Tracker, measure: Callable[[], tuple[np.ndarray, np.ndarray]],
                 report: Callable[[np.ndarray, np.ndarray], np.ndarray], rng: np.random.Generator | None = None):
        self.config = config
        self.measure, self.report = measure, report
        self.rng = rng if rng is not None else np.random.default_rng()
        # measurements of the last latency + 1 control steps, oldest first
        self._history: collections.deque = collections.deque(maxlen=config.latency + 1)
        self.value: np.ndarray | None = None  #: the last report [D] (held between refreshes and on dropout)
        self.valid = False  #: whether the last refresh reported
        self.refreshes = 0  #: refreshes since construction (dropouts included)

    def reset(self) -> None:
        """The episode starts: forget the last report and measure the objects now."""
        self._history.clear()
        self._history.append(self.measure())
        self.value, self.valid = None, False

    def record(self) -> None:
        """After each control step: keep the step's measurement (only needed with a latency)."""
        if self.config.latency:
            self._history.append(self.measure())

    def refresh(self) -> tuple[np.ndarray, bool]:
        """A new report: the measurement of ``latency`` steps ago with fresh noise, or (a dropout)
        the last report held, flagged invalid."""
        cfg = self.config
        self.refreshes += 1
        if self.value is not None and cfg.dropout and self.rng.random() < cfg.dropout:
            self.valid = False
            return self.value, self.valid
        points, counts = self._history[0] if cfg.latency else self.measure()
        points = np.asarray(points, dtype=np.float64)
        if cfg.sigma:
            points = points + self.rng.normal(0.0, cfg.sigma, points.shape)
        self.value = np.asarray(self.report(points, np.asarray(counts, dtype=np.float64)), dtype=np.float64)
        self.valid = True
        return self.value, self.valid
