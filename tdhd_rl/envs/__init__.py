"""Simulated dual-arm surgical environments (PyBullet) and their scripted experts.

The task suites are objects (:data:`SUITES`, one per ``tasks/<suite>.py``); the envs, the
hardware env's simulated backend and the experts ask them for everything suite-specific.

>>> from tdhd_rl.envs import make_env, make_expert
>>> env = make_env("needle_reach", privileged=True, seed=0)   # doctest: +SKIP
>>> rollout = env.rollout(150, make_expert(env))              # doctest: +SKIP
"""
from __future__ import annotations

from tdhd_rl.envs.experts import PerturbedExpert, PolicyTakeover, expert_action, make_expert
from tdhd_rl.envs.surgical_env import Disturbances, Randomization, SurgicalEnv
from tdhd_rl.envs.tracking import Tracker
from tdhd_rl.envs.tasks import SUITES, TASKS
from tdhd_rl.envs.tasks.spec import ACTION_LAYOUT, STATE_LAYOUT

__all__ = [
    "ACTION_LAYOUT",
    "Disturbances",
    "PerturbedExpert",
    "PolicyTakeover",
    "Randomization",
    "STATE_LAYOUT",
    "SUITES",
    "SurgicalEnv",
    "TASKS",
    "Tracker",
    "expert_action",
    "make_env",
    "make_expert",
]


def make_env(name: str, **overrides) -> SurgicalEnv:
    """Build the task env ``name`` (a key of ``TASKS``) with keyword overrides of
    :class:`SurgicalEnv` (``observation`` = ``"image"`` | ``"state"`` | ``"image+state"``,
    ``tracker`` (:class:`Tracker` or a dict of its fields), ``image_size``, ``privileged``,
    ``randomization``, ``disturbances``, ``max_steps``, ``seed``).

    >>> env = make_env("needle_reach", observation="state", tracker={"sigma": 0.001}, seed=0)  # doctest: +SKIP
    >>> env.reset()["observation", "tracked"].shape                                           # doctest: +SKIP
    torch.Size([9])
    """
    if name not in TASKS:
        raise ValueError(f"unknown env {name!r}; choose one of {sorted(TASKS)}.")
    return SurgicalEnv(task=name, **overrides)
