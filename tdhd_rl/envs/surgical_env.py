"""The PyBullet dual-arm surgical task env (TorchRL ``EnvBase``)."""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase

from tdhd_rl import keys
from tdhd_rl.observation import mode_parts
from tdhd_rl.envs.experts import suite_expert_action
from tdhd_rl.envs.geometry import tool_rotvec
from tdhd_rl.envs.platform import ARMS
from tdhd_rl.envs.tasks import SUITES, TASKS, TaskSpec, suite_id
from tdhd_rl.envs.tasks.spec import ACTION_LAYOUT, SAFETY_FLAGS, STATE_LAYOUT, task_specs
from tdhd_rl.envs.tracking import Tracker, TrackerModel, tracker_rng

# ACTION_LAYOUT, STATE_LAYOUT, SAFETY_FLAGS and task_specs live in tdhd_rl.envs.tasks.spec (no
# simulator there); they stay importable from here, where users have imported them from
__all__ = ["ACTION_LAYOUT", "Disturbances", "Randomization", "SAFETY_FLAGS", "STATE_LAYOUT", "SurgicalEnv", "Tracker", "task_specs"]

@dataclass
class Randomization:
    """Per-episode randomization of the initial scene (true units)."""

    needle_xy: float = 0.03  #: half-range of the needle midpoint position around the centre [m]
    needle_yaw: float = math.pi  #: half-range of the needle tangent's yaw [rad]
    phantom_xy: float = 0.01  #: half-range of the phantom pad placement [m]
    lesion_xy: float = 0.025  #: tissue: half-range of the lesion position around the centre [m]
    lesion_yaw: float = 0.4  #: tissue: half-range of the lesion's yaw about pi / 2 [rad]
    stiffness: tuple[float, float] = (25.0, 40.0)  #: tissue: per-trial membrane stiffness range (sim units)


@dataclass
class Disturbances:
    """Disturbances during an episode; all off by default (unit tests), on in eval configs."""

    needle_slip: float = 0.0  #: per-step probability of a slip of the held needle
    slip_angle: float = 0.3  #: std of one slip's rotation about the jaw axis [rad]
    phantom_shift: float = 0.0  #: std of one mid-episode shift of the phantom (and loose needle) [m]
    actuation_noise: float = 0.0  #: std of the TCP target position noise [m]
    camera_jitter: float = 0.0  #: std of the exterior camera eye position noise [m]
    latency: int = 0  #: control latency in steps (actions apply this many steps late)
    boundary_drift: float = 0.0  #: tissue: slide of the held lesion toward its pedicle per unit strain [m/s]
    stiffness_variation: float = 0.0  #: tissue: extra relative half-range of the per-trial stiffness


class SurgicalEnv(EnvBase):
    """A dual-arm surgical task at 30 Hz: one of ``tdhd_rl.envs.tasks.TASKS``.

    Observations follow torchrl's canonical VLA layout (see ``docs/envs.md``): three camera views
    (exterior RGB-D, left- and right-wrist RGB) as uint8 ``3 x H x W``, the proprioception
    (:data:`STATE_LAYOUT`), the stage index, the stage instruction (text), the
    success of every stage at ``("success", <stage>)`` and the safety layer's clamp flags at
    ``("safety", <flag>)``. With ``privileged=True`` the simulator state the experts and success
    checks use is exposed at ``("privileged", ...)``. Everything suite-specific (scene, placement,
    success predicates, privileged extras, disturbances of the objects, expert) comes from the
    task's suite object (:data:`tdhd_rl.envs.tasks.SUITES`), at :attr:`suite`.

    The env honours the chunk executor's ``"render_observation"`` flag: it renders the cameras
    only where the flag is True or the episode ends; other steps return the last frames.

    ``observation`` picks what stands for the scene (docs/envs.md, "Observation modes"):
    ``"image"`` the camera views above; ``"state"`` the tracked object state in their place,
    ``("observation", "tracked")`` (the suite's :attr:`~tdhd_rl.envs.tasks.suite.Suite.tracked_layout`)
    and ``("observation", "tracked_valid")``, from the simulator through the :class:`Tracker`
    model (noise, dropout, latency), refreshed where the cameras would render, and no camera is
    ever rendered; ``"image+state"`` both. With ``privileged=True`` a state mode also exposes the
    noise-free report at ``("privileged", "tracked")``. The tracker draws from a random stream of
    its own, seeded with the env, so an episode's simulation is the same in every mode.

    Keyword Args:
        task (str): a key of ``TASKS`` (``needle_reach``, ..., ``tissue``).
        observation (str): ``"image"`` (default), ``"state"`` or ``"image+state"``.
        tracker (Tracker | dict): the tracker model of the state modes (default: 0.5 mm noise,
            no dropout, no latency).
        image_size (tuple): (height, width) of every camera. Defaults to (64, 64).
        privileged (bool): expose ``("privileged", ...)``. Defaults to False.
        randomization (Randomization | dict): initial-state randomization.
        disturbances (Disturbances | dict): disturbances (default: none).
        max_steps (int, optional): time limit; defaults to the task's.
        seed (int, optional): seed of the env's ``numpy.random.Generator``.
    """

    def __init__(
        self,
        *,
        task: str = "needle_reach",
        observation: str = "image",
        tracker: Tracker | dict | None = None,
        image_size: tuple[int, int] = (64, 64),
        privileged: bool = False,
        randomization: Randomization | dict | None = None,
        disturbances: Disturbances | dict | None = None,
        max_steps: int | None = None,
        seed: int | None = None,
        device=None,
    ):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; choose one of {sorted(TASKS)}.")
        self._images, self._tracked = mode_parts(observation, name=f"SurgicalEnv(task={task!r}) observation")
        self.observation = observation  #: the observation mode
        self.tracker = _dataclass(Tracker, tracker)  #: the tracker model's settings (state modes)
        if len(image_size) != 2 or min(image_size) < 8:
            raise ValueError(f"image_size must be (height, width) >= 8, got {tuple(image_size)!r}.")
        self.spec_task: TaskSpec = TASKS[task]
        self.max_steps = int(max_steps or self.spec_task.max_steps)
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}.")
        self.randomization = _dataclass(Randomization, randomization)
        self.disturbances = _dataclass(Disturbances, disturbances)
        if self.disturbances.latency < 0:
            raise ValueError(f"latency must be >= 0 steps, got {self.disturbances.latency}.")
        low, high = (float(v) for v in self.randomization.stiffness)
        if not 0 < low <= high:
            raise ValueError(f"randomization.stiffness must be a range 0 < low <= high, got {self.randomization.stiffness!r}.")
        if not self.disturbances.boundary_drift >= 0:
            raise ValueError(f"boundary_drift must be >= 0, got {self.disturbances.boundary_drift!r}.")
        if not 0 <= self.disturbances.stiffness_variation < 1:
            raise ValueError(f"stiffness_variation must be in [0, 1), got {self.disturbances.stiffness_variation!r}.")
        super().__init__(batch_size=torch.Size([]), device="cpu" if device is None else device)
        self.privileged = bool(privileged)
        #: the task's suite object: everything suite-specific is asked of it
        self.suite = SUITES[self.spec_task.suite]
        self.scene = self.suite.make_scene(image_size=tuple(int(v) for v in image_size))
        self.scene.camera_jitter = self.disturbances.camera_jitter
        self.stages = self.spec_task.stages
        self.instructions = [self.suite.instructions[s] for s in self.stages]
        self._rng = np.random.default_rng()
        self._tracker_model = None
        if self._tracked:
            self._tracker_model = TrackerModel(
                self.tracker, measure=lambda: self.suite.tracked_measure(self.scene), report=self.suite.tracked_state
            )
        self._make_specs()
        self._frames: dict | None = None
        self.render_count = 0
        self._set_seed(seed)

    # -- specs ----------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        specs = task_specs(self.scene.cfg, self.stages, self.instructions, observation=self.observation,
                           tracked_dim=self.suite.tracked_dim)
        if self.privileged:
            specs["observation"][keys.PRIVILEGED] = Composite({k: Unbounded(v.shape) for k, v in self._privileged().items()})
        self.observation_spec = specs["observation"]
        self.state_spec = specs["state"]
        self.action_spec = specs["action"]
        self.reward_spec = specs["reward"]
        self.done_spec = specs["done"]

    # -- privileged state -----------------------------------------------------------------------
    def _privileged(self) -> dict[str, np.ndarray]:
        scene = self.scene
        out = {}
        for side in ARMS:
            pos, quat = scene.tcp_pose(side)
            out[f"tcp_{side}_pos"], out[f"tcp_{side}_quat"] = pos, quat
            out[f"jaw_{side}"] = scene.jaw_angles(side)
            out[f"target_{side}_pos"] = self._setpoint(side)
        out.update(self.suite.privileged(scene, grasp_t=self._style_t))
        out["grasped"] = np.array([scene.grasped(s) for s in ARMS], dtype=np.float32)
        out["style"] = self._style.astype(np.float32)
        out["surface_z"] = np.array([scene.cfg.surface_z])
        out["stage_id"] = np.array(self.suite.stages.index(self._current_stage()), dtype=np.int64)
        out["suite_id"] = np.array([suite_id(self.suite.name)], dtype=np.int64)
        if self._tracked:
            out["tracked"] = self.suite.tracked_truth(scene)
        return out

    def _setpoint(self, side: str) -> np.ndarray:
        """The TCP position ``side`` was last commanded to: under control latency the newest
        command still in flight (what the scripted experts plan their next step from, as a
        robot's trajectory generator continues from its last command; planning from the applied
        target instead halves their speed at one step of latency), else the applied target."""
        queue = self._queue  # None while the specs are built
        if queue:
            i = ARMS.index(side)
            return np.asarray(queue[-1][7 * i: 7 * i + 3], dtype=np.float64)
        return self.scene.targets[side]["pos"]

    def _frame(self) -> dict:
        return self.suite.frame(self.scene)

    def _stage_success(self, stage: str) -> bool:
        return self.suite.stage_success(stage, self.scene, self._reference)

    def _current_stage(self) -> str:
        return self.stages[min(self._stage, len(self.stages) - 1)]

    # -- observation ---------------------------------------------------------------------------
    def _render_frames(self) -> None:
        frames = {}
        for cam in keys.CAMERAS:
            rgb, depth = self.scene.render(cam, depth=cam == keys.EXTERIOR)
            frames[cam] = torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1)))
            if depth is not None:
                frames["depth"] = torch.from_numpy(depth).unsqueeze(0)
        self._frames = frames
        self.render_count += 1

    @property
    def tracker_refreshes(self) -> int:
        """Refreshes of the tracker since construction (dropouts included; 0 in ``image`` mode),
        the state modes' counterpart of :attr:`render_count`."""
        return 0 if self._tracker_model is None else self._tracker_model.refreshes

    def _refresh_observation(self) -> None:
        """Render the cameras (image modes) and refresh the tracker (state modes): at reset, at
        the steps the ``"render_observation"`` flag asks for and at an episode's end."""
        if self._images:
            self._render_frames()
        if self._tracked:
            self._tracker_model.refresh()

    def _observation(self, success: dict, safety: dict) -> TensorDict:
        scene = self.scene
        joint = np.concatenate([scene.arm_joints(s) for s in ARMS])
        tcp = np.concatenate([np.concatenate([p, tool_rotvec(q)]) for p, q in (scene.tcp_pose(s) for s in ARMS)])
        instrument = np.concatenate([scene.jaw_angles(s) for s in ARMS])
        # one float32 conversion for the whole state, each key a view of its own disjoint part
        # of the buffer (a conversion per small array costs tens of microseconds each)
        state = np.concatenate([joint, tcp, instrument])
        parts = _float32_views([state, joint, tcp, instrument])
        stage = min(self._stage, len(self.stages) - 1)
        values = np.array([bool(v) for v in success.values()] + [bool(safety.get(f, False)) for f in SAFETY_FLAGS])
        flags = [torch.from_numpy(values[i:i + 1]) for i in range(len(values))]  # [1] each, one buffer
        obs = {}
        if self._images:
            obs["image"] = {cam: self._frames[cam] for cam in keys.CAMERAS}
            obs["depth"] = {keys.EXTERIOR: self._frames["depth"]}
        obs.update({
            "state": parts[0],
            "joint_pos": parts[1],
            "tcp_pose": parts[2],
            "instrument": parts[3],
            "stage": torch.tensor(stage, dtype=torch.int64),
        })
        if self._tracked:
            model = self._tracker_model
            obs[keys.TRACKED[1]] = torch.from_numpy(model.value.astype(np.float32))
            obs[keys.TRACKED_VALID[1]] = torch.tensor([model.valid])
        out = {
            keys.OBSERVATION: obs,
            keys.INSTRUCTION: self.instructions[stage],
            keys.SUCCESS: dict(zip(success, flags)),
            keys.SAFETY: dict(zip(SAFETY_FLAGS, flags[len(success):])),
            keys.RENDER: torch.tensor(True),
        }
        if self.privileged:
            priv = self._privileged()
            out[keys.PRIVILEGED] = dict(zip(priv, _float32_views(list(priv.values()))))
        return TensorDict(out, batch_size=[], device=self.device)

    # -- episode ---------------------------------------------------------------------------------
    def _sample_episode(self) -> None:
        rng, r = self._rng, self.randomization
        self._style = np.array([
            rng.uniform(0.6, 1.0),  # speed factor
            rng.uniform(0.012, 0.03),  # hover height [m]
            rng.uniform(0.04, 0.06),  # handover height [m]
        ])
        # grasp points along the arc: left near the midpoint (within the reach tolerance), right
        # on one side, far enough from the left jaws
        t_right = rng.uniform(0.9, 1.2)
        self._style_t = (rng.uniform(-0.1, 0.1), t_right)
        phantom_xy = rng.uniform(-r.phantom_xy, r.phantom_xy, 2)
        # the suite's per-trial draws (and style redraws) come before its objects' placement:
        # the order of the draws is what a seed reproduces
        trial = self.suite.sample_trial(rng, self._style, r, self.disturbances)
        self.suite.place(self.scene, rng, r, phantom_xy=phantom_xy, **trial)

        d = self.disturbances
        self._shift_step = int(rng.integers(10, max(11, self.max_steps // 2))) if d.phantom_shift else -1
        self._queue = collections.deque()
        self._stage = 0
        self._steps = 0
        self._reference = None
        for _ in range(10):  # let the needle (the lesion) settle on the pad (the membrane)
            self.scene.step_physics()
        self._reference = self._frame()

    def _run_setup(self) -> bool:
        """Produce the state the predecessor stages leave, with the expert, without rendering
        and without disturbances (they act on the evaluated stage only)."""
        disturbances, self.disturbances = self.disturbances, Disturbances()
        self.suite.set_disturbances(self.scene, self.disturbances)
        try:
            return self._run_expert_stages()
        finally:
            self.disturbances = disturbances
            self.suite.set_disturbances(self.scene, disturbances)

    def _run_expert_stages(self) -> bool:
        for stage in self.spec_task.setup_stages:
            for _ in range(self.suite.subtask(stage).max_steps):
                priv = self._privileged()
                priv["stage_id"] = np.array(self.suite.stages.index(stage))
                self._apply(suite_expert_action(priv))
                if self._stage_success(stage):
                    break
            else:
                return False
        self._queue.clear()  # the episode starts with no action in flight
        return True

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        for _ in range(10):
            self._sample_episode()
            if self._run_setup():
                break
        else:
            raise RuntimeError(
                f"{self.spec_task.name}: the expert could not produce the start state "
                f"(stages {self.spec_task.setup_stages}) in 10 tries."
            )
        if self._tracked:
            self._tracker_model.reset()  # the tracker acquires the objects where the episode starts
        self._refresh_observation()
        success = {s: False for s in self.stages}
        out = self._observation(success, {})
        out.update(self.full_done_spec.zero())
        return out

    def _apply(self, action: np.ndarray) -> dict:
        """Safety-filter and apply one 14-D action, step the physics; return the clamp flags."""
        d, scene = self.disturbances, self.scene
        if d.latency:  # the action applied now is the one sent `latency` steps ago
            self._queue.append(action)
            if len(self._queue) <= d.latency:
                action = np.concatenate([
                    [*scene.targets[s]["pos"], *tool_rotvec(scene.targets[s]["quat"]), scene.targets[s]["jaw"]]
                    for s in ARMS
                ])
            else:
                action = self._queue.popleft()
        flags = {f: False for f in SAFETY_FLAGS}
        for i, side in enumerate(ARMS):
            a = action[7 * i: 7 * i + 7]
            target, clamped = scene.safety_filter(side, a[0:3], a[3:6], a[6])
            noise = self._rng.normal(0.0, d.actuation_noise, 3) if d.actuation_noise else None
            scene.set_target(side, target, tracking_error=noise)
            for k, v in clamped.items():
                flags[k] |= v
            self.suite.disturb_grasp(scene, side, self._rng, d)
        if self._steps == self._shift_step:
            scene.shift_phantom(self._rng.normal(0.0, d.phantom_shift, 2))
        scene.step_physics()
        return flags

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        if not isinstance(action, torch.Tensor) or tuple(action.shape) != (14,):
            raise ValueError(
                f"{self.spec_task.name}: the action must be a tensor of shape (14,), got "
                f"{tuple(getattr(action, 'shape', ())) or type(action).__name__}."
            )
        if not bool(torch.isfinite(action).all()):
            raise ValueError(
                f"{self.spec_task.name}: non-finite action {action.tolist()}; the simulation was not touched."
            )
        flags = self._apply(action.detach().cpu().double().numpy())
        self._steps += 1
        success = {}
        for i, stage in enumerate(self.stages):
            ok = i <= self._stage and self._stage_success(stage)
            success[stage] = ok
        if success[self._current_stage()] and self._stage < len(self.stages) - 1:
            self._stage += 1
        terminated = bool(success[self.stages[-1]])
        truncated = not terminated and self._steps >= self.max_steps
        if self._tracked:
            self._tracker_model.record()
        render = tensordict.get(keys.RENDER, None)
        if render is None or bool(render) or terminated or truncated:
            self._refresh_observation()
        out = self._observation(success, flags)
        out.set(keys.REWARD, torch.tensor([float(terminated)]))
        out.set(keys.TERMINATED, torch.tensor([terminated]))
        out.set(keys.TRUNCATED, torch.tensor([truncated]))
        out.set(keys.DONE, torch.tensor([terminated or truncated]))
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        self.scene._jitter_rng = np.random.default_rng(None if seed is None else seed + 1)
        if self._tracker_model is not None:
            # a stream of its own: the tracker's draws never shift the simulation's, so an
            # episode is the same in every observation mode
            self._tracker_model.rng = tracker_rng(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.scene.close()
        super().close(raise_if_closed=raise_if_closed)

    _reference = None
    _queue = None  #: actions in flight under control latency (set in __init__ after the specs)
    _style = np.zeros(3)
    _style_t = (0.0, 1.0)
    _stage = 0


def _float32_views(arrays: list) -> list[torch.Tensor]:
    """``arrays`` as float32 tensors of their shapes, converted in one go: disjoint views of one
    buffer (the same values as converting each)."""
    arrays = [np.asarray(a) for a in arrays]
    flat = np.concatenate([a.reshape(-1) for a in arrays]).astype(np.float32)
    out, start = [], 0
    for a in arrays:  # numpy slicing + from_numpy: a few times cheaper than torch's split and view
        out.append(torch.from_numpy(flat[start:start + a.size].reshape(a.shape)))
        start += a.size
    return out


def _dataclass(cls, value):
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    try:
        return cls(**dict(value))
    except TypeError as err:
        raise ValueError(f"bad {cls.__name__} options {dict(value)!r}: {err}") from None
