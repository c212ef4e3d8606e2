"""Real-time chunking: inpaint the next chunk against the one the arm keeps executing.

Black, Galliker, Levine 2025, "Real-Time Execution of Action Chunking Flow Policies"
(arXiv:2506.07339). With an inference delay of ``d`` control steps the arm executes the running
chunk's next ``d`` actions while the new chunk is computed (the executor's
``latency="concurrent"``); the new chunk is sampled with soft-masked inpainting guidance towards
what is left of the running one: its first ``d`` actions (the ones the arm executes anyway)
weighted 1, the rest of the overlap with exponentially decaying weights, nothing beyond it. This
transform builds the guidance target and the mask from the executor's report; the sampler does
the guidance (:mod:`tdhd_rl.modules.inpainting`).
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform

from tdhd_rl import keys

__all__ = ["SCHEDULES", "RealTimeChunking", "rtc_prefix_weights"]

#: the soft masks of :func:`rtc_prefix_weights` (the reference code's ``PrefixAttentionSchedule``)
SCHEDULES = ("exp", "linear", "ones", "zeros")


def rtc_prefix_weights(carry: torch.Tensor, overlap: torch.Tensor, horizon: int, schedule: str = "exp") -> torch.Tensor:
    """The soft mask ``W`` ``[*B, H]`` of real-time chunking, per env.

    ``carry`` int ``[*B]`` is the delay ``d`` (steps of the new chunk the arm executes from the
    running one), ``overlap`` int ``[*B]`` the number of the running chunk's own actions left
    (``H - s`` in the paper, ``s`` the steps it ran). The paper's mask (Eq. 5, ``schedule="exp"``,
    what its experiments use), with ``c_i = (overlap - i) / (overlap - d + 1)``::

        W_i = 1                          i < d
        W_i = c_i (e^{c_i} - 1) / (e - 1)  d <= i < overlap
        W_i = 0                          i >= overlap

    ``"linear"``: ``c_i`` on the decaying part; ``"ones"``: 1 up to the overlap; ``"zeros"``: only
    the first ``d`` steps (hard masking, the paper's ablation). Where the running chunk runs out
    during the delay (``overlap < d``) the arm repeats its last action, and those ``d`` steps keep
    weight 1 (the reference code shrinks ``d`` to the overlap instead). ``carry = 0`` and
    ``overlap = 0`` (no running chunk: an episode's first) give all zeros.
    """
    if schedule not in SCHEDULES:
        raise ValueError(f"RTC schedule must be one of {SCHEDULES}, got {schedule!r}.")
    carry = torch.as_tensor(carry, dtype=torch.int64)
    overlap = torch.as_tensor(overlap, dtype=torch.int64, device=carry.device)
    i = torch.arange(horizon, device=carry.device)
    d, end = carry.unsqueeze(-1), overlap.unsqueeze(-1)
    frozen = i < d
    if schedule == "zeros":
        decay = torch.zeros(i.shape, dtype=torch.float32, device=carry.device).expand(*end.shape[:-1], horizon)
    elif schedule == "ones":
        decay = torch.ones(i.shape, dtype=torch.float32, device=carry.device).expand(*end.shape[:-1], horizon)
    else:
        c = ((end - i) / (end - d + 1).clamp(min=1)).clamp(0.0, 1.0).float()
        decay = c * torch.expm1(c) / (math.e - 1) if schedule == "exp" else c
    return torch.where(frozen, 1.0, torch.where(i < end, decay, 0.0))


class RealTimeChunking(Transform):
    """Env-side half of real-time chunking: the guidance target and mask the sampler reads.

    Sits in the env stack above a :class:`~tdhd_rl.transforms.ChunkExecutor` with
    ``latency="concurrent"`` (:func:`~tdhd_rl.transforms.execution_stack` puts it there with
    ``rtc=RealTimeChunking(...)``). On every observation (each outer step's ``"next"`` and every
    reset) it reads what the arm will execute next, ``("exec", "remaining")`` (env units, from the
    running chunk's next action), ``("exec", "remaining_len")`` and ``("exec", "next_carry")``,
    and writes, per env:

    - ``("rtc", "target")`` ``[*B, H, A]``: those actions in the policy's space, normalized and
      relative to this observation (``unnormalizer.to_policy_space(remaining, observation)``: a
      policy with relative actions predicts them against the state it observes now);
    - ``("rtc", "weights")`` ``[*B, H]``: the soft mask :func:`rtc_prefix_weights`, all zero for
      an env whose episode just started (no running chunk: no guidance).

    The policy's sampler, with ``policy.set_inpainting_guidance(max_guidance_weight)``, guides its
    Euler loop with them. A strategy then picks the length of the guided chunk as it would any other
    (TDHD's divergence, a fixed ``s``, ...): real-time chunking changes how the chunk is sampled,
    not how much of it runs.

    Args:
        unnormalizer: the policy's :class:`~tdhd_rl.transforms.UnnormalizeChunk`
            (``policy.unnormalizer()``), or None where the policy's chunks are in the env's units.

    Keyword Args:
        schedule (str): the soft mask, one of :data:`SCHEDULES`. Defaults to ``"exp"`` (the paper's).
        max_guidance_weight (float): beta, the clip of the guidance weight, finite and >= 0. Defaults
            to 5 (the paper's). Read by :func:`~tdhd_rl.transforms.execution_stack`, which sets it on
            the policy.
    """

    def __init__(self, unnormalizer=None, *, schedule: str = "exp", max_guidance_weight: float = 5.0):
        if schedule not in SCHEDULES:
            raise ValueError(f"RealTimeChunking schedule must be one of {SCHEDULES}, got {schedule!r}.")
        if isinstance(max_guidance_weight, bool) or not isinstance(max_guidance_weight, (int, float)) or not (
                0 <= max_guidance_weight < float("inf")):
            raise ValueError(f"RealTimeChunking max_guidance_weight must be a finite number >= 0, got {max_guidance_weight!r}.")
        frame = getattr(unnormalizer, "action_frame", None)
        if frame is not None and frame.reference == "estimate":
            raise ValueError("RealTimeChunking re-expresses the running chunk in the new chunk's frame before the policy runs; "
                             "a policy in the estimated object frame (delta_reference='estimate') makes that frame's reference "
                             "in the same call, so it cannot be guided this way.")
        super().__init__()
        self.unnormalizer = unnormalizer
        self.schedule = schedule
        self.max_guidance_weight = float(max_guidance_weight)

    def _guide(self, tensordict: TensorDictBase) -> TensorDictBase:
        remaining = tensordict.get(keys.EXEC_REMAINING, None)
        if remaining is None:
            raise KeyError(
                f"{type(self).__name__} reads what the arm executes next from {keys.EXEC_REMAINING!r}: put a "
                f"ChunkExecutor(latency='concurrent') below it (execution_stack(..., latency='concurrent', rtc=...))."
            )
        target = remaining if self.unnormalizer is None else self.unnormalizer.to_policy_space(remaining, tensordict)
        weights = rtc_prefix_weights(tensordict.get(keys.EXEC_NEXT_CARRY), tensordict.get(keys.EXEC_REMAINING_LEN),
                                     remaining.shape[-2], self.schedule)
        tensordict.set(keys.RTC_TARGET, target.to(remaining.dtype))
        tensordict.set(keys.RTC_WEIGHTS, weights.to(remaining))
        return tensordict

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._guide(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._guide(tensordict_reset)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if keys.EXEC_REMAINING not in observation_spec.keys(True, True):
            raise KeyError(
                f"{type(self).__name__} needs a ChunkExecutor(latency='concurrent') below it, which reports "
                f"{keys.EXEC_REMAINING!r}; the observations here have none."
            )
        remaining = observation_spec[keys.EXEC_REMAINING]
        batch = observation_spec.shape
        observation_spec[keys.RTC_TARGET] = Unbounded(shape=remaining.shape, dtype=remaining.dtype, device=remaining.device)
        observation_spec[keys.RTC_WEIGHTS] = Bounded(0.0, 1.0, shape=(*batch, remaining.shape[-2]), dtype=remaining.dtype,
                                                     device=remaining.device)
        return observation_spec

    def __repr__(self) -> str:
        return f"{type(self).__name__}(schedule={self.schedule!r}, max_guidance_weight={self.max_guidance_weight})"
