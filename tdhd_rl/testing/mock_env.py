"""A small mock dual-arm env: the observation layout of the PyBullet envs, none of their physics.

It is a test double for fast tests and docs, not a substitute for the simulated tasks.
"""
from __future__ import annotations

import torch
from tensordict import NonTensorStack, TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from tdhd_rl import keys

__all__ = ["MockDualArmEnv", "ACTION_LAYOUT", "STATE_LAYOUT"]

#: 14-D action, normalized workspace units in [-1, 1]: per arm the target TCP position (3),
#: rotation vector (3) and jaw opening (1; +1 open, -1 closed). Left arm first.
ACTION_LAYOUT = (
    ("left_pos", 3), ("left_rot", 3), ("left_jaw", 1),
    ("right_pos", 3), ("right_rot", 3), ("right_jaw", 1),
)
#: ("observation", "state") is the concatenation of these named parts, in this order.
STATE_LAYOUT = ((keys.JOINT_POS, 12), (keys.TCP_POSE, 12), (keys.INSTRUMENT, 4))

_STAGES = ("reach", "grasp")
_INSTRUCTIONS = (
    "reach the target with the left instrument",
    "close the left jaws on the target",
)


class MockDualArmEnv(EnvBase):
    """Two point "arms" in a unit box, a target to reach with the left one, then grasp.

    Stages: ``reach`` (left TCP within ``success_tol`` of the target) and ``grasp`` (reached and
    left jaw closed below -0.5). ``terminated`` on grasp success, ``truncated`` after
    ``max_steps``; reward 1 on the terminating step (sparse). Each step moves the TCPs toward the
    commanded pose by at most ``max_speed``; commands outside [-1, 1] or faster than that are
    clamped and the clamp is reported at ``("safety", "workspace")`` / ``("safety", "velocity")``.
    The target drifts by ``target_drift`` (std per step): a disturbance that punishes stale
    open-loop chunks.

    Observations follow the real envs' layout (:mod:`tdhd_rl.keys`): three tiny procedurally drawn
    RGB views plus exterior depth, the state parts of :data:`STATE_LAYOUT` (``joint_pos`` here is a
    fixed nonlinear function of the TCP pose, not kinematics), the stage index and instruction,
    and the target at ``("privileged", "target")`` for the stand-in policy.

    It honours the ``"_step"`` partial-step mask and the ``"render_observation"`` flag: cameras
    are drawn only where the flag is True or the env is done (otherwise the previous frame is
    returned); ``render_count`` counts draws per env.

    Keyword Args:
        batch_size (sequence of int): vectorized copies. Defaults to ``()``.
        image_size (int): side of the square views. Defaults to 16.
        max_steps (int): time limit in steps. Defaults to 120.
        max_speed (float): largest TCP displacement per step. Defaults to 0.05.
        success_tol (float): reach tolerance. Defaults to 0.08.
        target_drift (float): std of the target's random walk per step. Defaults to 0.
        actuation_noise (float): std of noise added to each TCP displacement. Defaults to 0.
        seed (int, optional): seed of the env's own ``torch.Generator``.
        device: the env's device.
    """

    def __init__(
        self,
        *,
        batch_size=(),
        image_size: int = 16,
        max_steps: int = 120,
        max_speed: float = 0.05,
        success_tol: float = 0.08,
        target_drift: float = 0.0,
        actuation_noise: float = 0.0,
        seed: int | None = None,
        device=None,
    ):
        for name, value, low in (("image_size", image_size, 4), ("max_steps", max_steps, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}.")
        for name, value in (("max_speed", max_speed), ("success_tol", success_tol)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value!r}.")
        for name, value in (("target_drift", target_drift), ("actuation_noise", actuation_noise)):
            if not value >= 0:
                raise ValueError(f"{name} must be non-negative, got {value!r}.")
        super().__init__(batch_size=torch.Size(batch_size), device="cpu" if device is None else device)
        self.image_size = image_size
        self.max_steps = max_steps
        self.max_speed = float(max_speed)
        self.success_tol = float(success_tol)
        self.target_drift = float(target_drift)
        self.actuation_noise = float(actuation_noise)
        self._make_specs()
        batch, dev = self.batch_size, self.device
        S = image_size
        for name, shape, dtype in (
            ("_tcp", (*batch, 12), torch.float32),
            ("_jaw", (*batch, 2), torch.float32),
            ("_target", (*batch, 3), torch.float32),
            ("_steps", batch, torch.int64),
            ("_stage", batch, torch.int64),
            ("_terminated", (*batch, 1), torch.bool),
            ("_truncated", (*batch, 1), torch.bool),
            ("render_count", batch, torch.int64),
            ("_rgb", (*batch, len(keys.CAMERAS), 3, S, S), torch.uint8),
            ("_depth", (*batch, 1, S, S), torch.float32),
        ):
            self.register_buffer(name, torch.zeros(shape, dtype=dtype, device=dev), persistent=False)
        self._rng = torch.Generator()
        self._set_seed(seed)

    # -- specs ----------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        batch, dev, S = self.batch_size, self.device, self.image_size
        obs = Composite(
            image=Composite(
                {cam: Unbounded((*batch, 3, S, S), dtype=torch.uint8, device=dev) for cam in keys.CAMERAS},
                shape=batch,
            ),
            depth=Composite({keys.EXTERIOR: Unbounded((*batch, 1, S, S), device=dev)}, shape=batch),
            state=Unbounded((*batch, sum(n for _, n in STATE_LAYOUT)), device=dev),
            stage=Bounded(0, len(_STAGES) - 1, shape=batch, dtype=torch.int64, device=dev),
            shape=batch,
        )
        for key, n in STATE_LAYOUT:
            obs[key[1:]] = Unbounded((*batch, n), device=dev)
        flag = lambda: Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=dev)  # noqa: E731
        self.observation_spec = Composite(
            {
                keys.OBSERVATION: obs,
                keys.INSTRUCTION: NonTensor(shape=batch, example_data=_INSTRUCTIONS[0], device=dev),
                keys.SUCCESS: Composite({s: flag() for s in _STAGES}, shape=batch),
                keys.SAFETY: Composite(workspace=flag(), velocity=flag(), shape=batch),
                keys.PRIVILEGED: Composite(target=Unbounded((*batch, 3), device=dev), shape=batch),
            },
            shape=batch,
        )
        # The render flag is an input (state) the env also echoes as an observation (always
        # True), so batched envs carry it and a plain rollout renders every step.
        self.observation_spec[keys.RENDER] = Categorical(2, shape=batch, dtype=torch.bool, device=dev)
        self.state_spec = Composite(
            {keys.RENDER: Categorical(2, shape=batch, dtype=torch.bool, device=dev)}, shape=batch
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(*batch, 14), device=dev)
        self.reward_spec = Unbounded((*batch, 1), device=dev)
        self.done_spec = Composite(
            {k: flag() for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)}, shape=batch
        )

    # -- helpers --------------------------------------------------------------------------------
    def _randn(self, *shape) -> torch.Tensor:
        return torch.randn(*shape, generator=self._rng).to(self.device)

    def _rand(self, *shape) -> torch.Tensor:
        return torch.rand(*shape, generator=self._rng).to(self.device)

    def _render(self, where: torch.Tensor) -> None:
        """Draw the views of the envs selected by the bool mask ``where`` [*B]."""
        if not bool(where.any()):
            return
        S = self.image_size
        lin = torch.linspace(-1, 1, S, device=self.device)
        gy, gx = torch.meshgrid(lin, lin, indexing="ij")

        def blob(center_xy):  # [*B, 2] -> [*B, S, S]
            d2 = (gx - center_xy[..., 0, None, None]) ** 2 + (gy - center_xy[..., 1, None, None]) ** 2
            return torch.exp(-d2 / (2 * (2.0 / S) ** 2))

        left, right, target = self._tcp[..., 0:2], self._tcp[..., 6:8], self._target[..., 0:2]
        ext = torch.stack([blob(left), blob(target), blob(right)], dim=-3)
        views = [ext]
        for tcp in (left, right):  # wrist views: the target and the other arm, relative to the TCP
            other = right if tcp is left else left
            views.append(torch.stack([blob(other - tcp), blob(target - tcp), blob(torch.zeros_like(tcp))], dim=-3))
        rgb = (torch.stack(views, dim=-4).clamp(0, 1) * 255).to(torch.uint8)
        depth = (1.0 - 0.2 * ext[..., 0:1, :, :] * self._tcp[..., 2, None, None, None]).to(torch.float32)
        mask = where.reshape(*where.shape, 1, 1, 1, 1)
        self._rgb = torch.where(mask, rgb, self._rgb)
        self._depth = torch.where(mask[..., 0, :, :, :], depth, self._depth)
        self.render_count = self.render_count + where.to(torch.int64)

    def _instructions(self):
        texts = [_INSTRUCTIONS[i] for i in self._stage.reshape(-1).tolist()]
        if not self.batch_size:
            return texts[0]
        return NonTensorStack(*texts).reshape(self.batch_size)

    def _observation(self, success: dict, safety: dict) -> TensorDict:
        tcp, jaw = self._tcp, self._jaw
        joint_pos = torch.tanh(tcp * 1.5)
        instrument = jaw.repeat_interleave(2, dim=-1)
        obs = {
            "image": {cam: self._rgb[..., i, :, :, :].clone() for i, cam in enumerate(keys.CAMERAS)},
            "depth": {keys.EXTERIOR: self._depth.clone()},
            "state": torch.cat([joint_pos, tcp, instrument], dim=-1),
            "joint_pos": joint_pos,
            "tcp_pose": tcp.clone(),
            "instrument": instrument,
            "stage": self._stage.clone(),
        }
        return TensorDict(
            {
                keys.OBSERVATION: obs,
                keys.INSTRUCTION: self._instructions(),
                keys.SUCCESS: success,
                keys.SAFETY: safety,
                keys.PRIVILEGED: {"target": self._target.clone()},
                keys.RENDER: torch.ones(self.batch_size, dtype=torch.bool, device=self.device),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    # -- EnvBase API ----------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        batch = self.batch_size
        reset = None if tensordict is None else tensordict.get("_reset", None)
        reset = (
            torch.ones(batch, dtype=torch.bool, device=self.device)
            if reset is None
            else reset.reshape(batch).to(self.device)
        )
        r = reset.unsqueeze(-1)
        tcp = torch.zeros(*batch, 12, device=self.device)
        tcp[..., 0:3] = self._rand(*batch, 3) * 0.6 - 0.3 + torch.tensor([-0.4, 0.0, 0.3], device=self.device)
        tcp[..., 6:9] = self._rand(*batch, 3) * 0.6 - 0.3 + torch.tensor([0.4, 0.0, 0.3], device=self.device)
        target = self._rand(*batch, 3) * 1.2 - 0.6
        target[..., 2] = -0.5
        self._tcp = torch.where(r, tcp, self._tcp)
        self._target = torch.where(r, target, self._target)
        self._jaw = torch.where(r, torch.ones_like(self._jaw), self._jaw)
        self._steps = torch.where(reset, 0, self._steps)
        self._stage = torch.where(reset, 0, self._stage)
        self._terminated = torch.where(r, False, self._terminated)
        self._truncated = torch.where(r, False, self._truncated)
        self._render(reset)
        zeros = torch.zeros(*batch, 1, dtype=torch.bool, device=self.device)
        out = self._observation(
            {s: zeros.clone() for s in _STAGES}, {"workspace": zeros.clone(), "velocity": zeros.clone()}
        )
        out.update(self.full_done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = self.batch_size
        action = tensordict.get(keys.ACTION).to(self.device)
        if not bool(torch.isfinite(action).all()):
            raise ValueError("MockDualArmEnv got a non-finite action.")
        live = tensordict.get("_step", None)
        live = torch.ones(batch, dtype=torch.bool, device=self.device) if live is None else live.reshape(batch)
        live1 = live.unsqueeze(-1)

        bounded = action.clamp(-1.0, 1.0)
        workspace = (bounded != action).any(-1, keepdim=True)
        goal = torch.cat([bounded[..., 0:6], bounded[..., 7:13]], dim=-1)
        delta = goal - self._tcp
        step = delta.clamp(-self.max_speed, self.max_speed)
        velocity = (step != delta).any(-1, keepdim=True)
        if self.actuation_noise:
            step = step + self.actuation_noise * self._randn(*batch, 12)
        tcp = (self._tcp + step).clamp(-1.0, 1.0)
        jaw = torch.stack([bounded[..., 6], bounded[..., 13]], dim=-1)
        target = self._target
        if self.target_drift:
            drift = self.target_drift * self._randn(*batch, 3)
            drift[..., 2] = 0.0
            target = (target + drift).clamp(-0.8, 0.8)

        self._tcp = torch.where(live1, tcp, self._tcp)
        self._jaw = torch.where(live1, jaw, self._jaw)
        self._target = torch.where(live1, target, self._target)
        self._steps = self._steps + live.to(torch.int64)

        reach = (self._tcp[..., 0:3] - self._target).norm(dim=-1, keepdim=True) < self.success_tol
        grasp = reach & (self._jaw[..., 0:1] < -0.5)
        self._stage = torch.where(live & reach.squeeze(-1), 1, self._stage)
        # Envs masked out by "_step" keep their previous done state.
        terminated = torch.where(live1, grasp, self._terminated)
        truncated = torch.where(live1, (self._steps >= self.max_steps).unsqueeze(-1) & ~grasp, self._truncated)
        self._terminated, self._truncated = terminated, truncated
        done = terminated | truncated

        render = tensordict.get(keys.RENDER, None)
        render = torch.ones(batch, dtype=torch.bool, device=self.device) if render is None else render.reshape(batch)
        self._render(live & (render | done.squeeze(-1)))
        out = self._observation(
            {"reach": reach & live1, "grasp": grasp & live1},
            {"workspace": workspace & live1, "velocity": velocity & live1},
        )
        out.set(keys.REWARD, (grasp & live1).to(torch.float32))
        out.set(keys.TERMINATED, terminated)
        out.set(keys.TRUNCATED, truncated)
        out.set(keys.DONE, done)
        return out

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._rng.manual_seed(int(seed))
