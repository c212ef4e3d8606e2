"""What every task env shares, whatever its suite: the task description (:class:`TaskSpec`),
the action and state layouts, the safety flags, the shared tolerances and the TorchRL specs
(:func:`task_specs`, used by the simulated env and the hardware env alike, so a policy trained
in simulation runs on the robot unchanged). No simulator is imported here.

>>> from tdhd_rl.envs.tasks.spec import ACTION_LAYOUT, task_specs
>>> from tdhd_rl.envs.platform import SceneConfig
>>> sum(n for _, n in ACTION_LAYOUT)
14
>>> task_specs(SceneConfig(), ("reach",), ["move the left instrument to the needle midpoint"])["action"].shape
torch.Size([14])
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded

from tdhd_rl import keys
from tdhd_rl.observation import mode_parts
from tdhd_rl.envs.platform import ARMS, JAW_LIMIT, SceneConfig

__all__ = ["ACTION_LAYOUT", "REACH_TOLERANCE", "SAFETY_FLAGS", "STATE_LAYOUT", "TaskSpec", "layout_start", "task_specs", "tcp_position_dims"]

REACH_TOLERANCE = 0.005  #: [m] TCP to the target point (needle midpoint, lesion point) of a reach

#: 14-D action, per arm (left first): target TCP position in the world frame [m] (3), target
#: TCP orientation as a rotation vector relative to the tool-down frame [rad] (3), jaw opening
#: per jaw [rad] (1, 0 = closed, 0.7 = fully open).
ACTION_LAYOUT = (
    ("left_pos", 3), ("left_rot", 3), ("left_jaw", 1),
    ("right_pos", 3), ("right_rot", 3), ("right_jaw", 1),
)
#: ("observation", "state") concatenates: joint positions [rad] (6 left, 6 right); TCP poses
#: (per arm position [m] and rotation vector relative to tool-down [rad]); the four instrument
#: motor readings (jaw1, jaw2 angle [rad], left then right).
STATE_LAYOUT = ((keys.JOINT_POS, 12), (keys.TCP_POSE, 12), (keys.INSTRUMENT, 4))


def layout_start(layout, name) -> int:
    """The first dim of entry ``name`` of a ``((name, size), ...)`` layout.

    >>> layout_start(ACTION_LAYOUT, "right_pos"), layout_start(STATE_LAYOUT, keys.TCP_POSE)
    (7, 12)
    """
    start = 0
    for entry, size in layout:
        if entry == name:
            return start
        start += size
    raise KeyError(f"{name!r} is not an entry of the layout {[entry for entry, _ in layout]}.")


def tcp_position_dims(side: str) -> tuple[int, int, int]:
    """The ``("observation", "state")`` dims of ``side``'s measured TCP position (``"left"``,
    ``"right"``): :data:`STATE_LAYOUT`'s TCP poses are per arm position (3) + rotation vector (3).

    >>> tcp_position_dims("left"), tcp_position_dims("right")
    ((12, 13, 14), (18, 19, 20))
    """
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}.")
    first = layout_start(STATE_LAYOUT, keys.TCP_POSE) + 6 * ("left", "right").index(side)
    return (first, first + 1, first + 2)
#: the clamps of the safety layer, reported at ("safety", <flag>)
SAFETY_FLAGS = ("workspace", "velocity", "jaw")


@dataclass(frozen=True)
class TaskSpec:
    """A task env: the stages it runs (success keys, in order) and the stages an expert runs
    during reset to produce the state its predecessor leaves."""

    name: str
    suite: str
    stages: tuple[str, ...]
    setup_stages: tuple[str, ...] = ()
    max_steps: int = 150


def task_specs(cfg: SceneConfig, stages: tuple[str, ...], instructions: list[str], *, observation: str = "image",
               tracked_dim: int = 0) -> dict:
    """The observation / action / reward / done / state specs of a task env, shared by the
    simulated env and the hardware env (:class:`~tdhd_rl.envs.hardware.HardwareDualArmEnv`),
    so a policy trained in simulation runs on the robot unchanged.

    ``observation`` (:data:`tdhd_rl.observation.OBSERVATION_MODES`): ``image`` has the camera views,
    ``state`` the tracked object state (``tracked_dim`` floats, the suite's
    ``tracked_layout``, and its validity flag) in their place, ``image+state`` both.

    The instruction goes out as text only: a policy tokenizes it with its own (checkpoint's)
    vocabulary, so no env publishes word ids another vocabulary would misread."""
    images, tracked = mode_parts(observation, name="task_specs")
    if tracked and not tracked_dim >= 1:
        raise ValueError(f"task_specs: observation={observation!r} needs the suite's tracked_dim >= 1, got {tracked_dim!r}.")
    h, w = cfg.image_size
    flag = lambda: Categorical(2, shape=(1,), dtype=torch.bool)  # noqa: E731
    parts = {}
    if images:
        parts["image"] = Composite({cam: Unbounded((3, h, w), dtype=torch.uint8) for cam in keys.CAMERAS})
        parts["depth"] = Composite({keys.EXTERIOR: Unbounded((1, h, w), dtype=torch.float32)})
    parts["state"] = Unbounded((sum(n for _, n in STATE_LAYOUT),))
    parts["stage"] = Bounded(0, len(stages) - 1, shape=(), dtype=torch.int64)
    if tracked:
        parts[keys.TRACKED[1]] = Unbounded((int(tracked_dim),))
        parts[keys.TRACKED_VALID[1]] = flag()
    obs = Composite(parts)
    for key, n in STATE_LAYOUT:
        obs[key[1:]] = Unbounded((n,))
    observation = Composite(
        {
            keys.OBSERVATION: obs,
            keys.INSTRUCTION: NonTensor(shape=(), example_data=instructions[0]),
            keys.SUCCESS: Composite({s: flag() for s in stages}),
            keys.SAFETY: Composite({f: flag() for f in SAFETY_FLAGS}),
            keys.RENDER: Categorical(2, shape=(), dtype=torch.bool),
        }
    )
    low, high = [], []
    for _ in ARMS:
        low += [*cfg.workspace_low, -math.pi, -math.pi, -math.pi, 0.0]
        high += [*cfg.workspace_high, math.pi, math.pi, math.pi, JAW_LIMIT]
    return {
        "observation": observation,
        "state": Composite({keys.RENDER: Categorical(2, shape=(), dtype=torch.bool)}),
        "action": Bounded(torch.tensor(low), torch.tensor(high), shape=(14,)),
        "reward": Unbounded((1,)),
        "done": Composite({k: flag() for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)}),
    }
