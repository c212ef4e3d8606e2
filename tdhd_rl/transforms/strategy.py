"""Shared plumbing of the horizon strategies (:class:`TDHDTransform`, :class:`FixedHorizon`).

A strategy reads the policy's K sampled trajectories ``("vla_action", "samples")``
``[*B, K, H, A]`` and writes the contract every chunk executor reads:

- ``("vla_action", "chunk")`` ``[*B, H, A]``: sample 0, the primary trajectory A1;
- ``("vla_action", "exec_len")`` int64 ``[*B]``: how many leading actions of it to execute;
- ``("vla_action", "divergence")`` ``[*B, H]``: the step-wise divergence between the samples
  (the largest over samples ``1..K-1`` from A1; NaN where ``K = 1`` gives nothing to compare).

It works in both places a TorchRL user puts such a thing:

- after the policy (``TensorDictSequential(policy, strategy)``, or called on a tensordict):
  ``forward`` writes the three entries next to the samples;
- inside the env stack, above a :class:`~tdhd_rl.transforms.ChunkExecutor`: the inverse
  direction turns the samples into chunk + length before the executor sees them, the env's
  action spec becomes the samples, and the outer step reports ``("exec", "exec_len")`` and
  ``("exec", "divergence")`` in ``"next"`` (a policy's own outputs do not survive ``env.step``).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

from tdhd_rl import keys
from tdhd_rl._validation import check_int
from tdhd_rl.transforms.horizon_rule import trajectory_divergence

__all__ = ["HorizonStrategy", "samples_divergence"]


def samples_divergence(samples: torch.Tensor) -> torch.Tensor:
    """Step-wise divergence of K sampled chunks ``[..., K, H, A]`` from the first one.

    With ``K = 2`` this is ``||A1_i - A2_i||_2``. With ``K > 2`` it is the largest divergence of
    any other sample from A1 at each step (the most pessimistic pairwise view of the spread).
    With ``K = 1`` there is nothing to compare and the result is NaN.
    """
    primary = samples[..., 0, :, :]
    if samples.shape[-3] == 1:
        return torch.full(primary.shape[:-1], float("nan"), dtype=samples.dtype, device=samples.device)
    others = samples[..., 1:, :, :]
    return trajectory_divergence(primary.unsqueeze(-3).expand_as(others), others).amax(dim=-2)


class HorizonStrategy(Transform):
    """Base class: turn sampled trajectories into (chunk, exec_len, divergence).

    Subclasses implement :meth:`select`. Keyword arguments name the keys (defaults in
    :mod:`tdhd_rl.keys`) and the number of samples ``num_samples`` the env-side spec announces.
    """

    #: smallest number of samples the strategy can work with
    min_samples: int = 1

    def __init__(
        self,
        *,
        num_samples: int,
        samples_key: NestedKey = keys.SAMPLES,
        chunk_key: NestedKey = keys.CHUNK,
        exec_len_key: NestedKey = keys.EXEC_LEN,
        divergence_key: NestedKey = keys.DIVERGENCE,
    ):
        num_samples = check_int(f"{type(self).__name__} num_samples", num_samples, minimum=self.min_samples)
        # The keys live in attributes of their own: Transform's in/out key lists assume a
        # one-to-one mapping, this transform maps one entry to three.
        super().__init__()
        self.num_samples = num_samples
        self.samples_key = samples_key
        self.chunk_key = chunk_key
        self.exec_len_key = exec_len_key
        self.divergence_key = divergence_key

    # -- the decision ----------------------------------------------------------------------
    def select(self, divergence: torch.Tensor) -> torch.Tensor:
        """Executed length, int64 ``divergence.shape[:-1]``, from ``[*B, H]`` divergence."""
        raise NotImplementedError

    def decide(self, samples: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(chunk, exec_len, divergence)`` from ``[*B, K, H, A]`` samples."""
        if not isinstance(samples, torch.Tensor) or not samples.is_floating_point():
            raise TypeError(
                f"{type(self).__name__}: {self.samples_key!r} must be a floating-point tensor "
                f"[*B, K, H, A], got {getattr(samples, 'dtype', type(samples).__name__)}."
            )
        if samples.ndim < 3:
            raise ValueError(
                f"{type(self).__name__}: {self.samples_key!r} must be shaped [*B, K, H, A], got "
                f"{tuple(samples.shape)}."
            )
        k = samples.shape[-3]
        if k < self.min_samples:
            raise ValueError(
                f"{type(self).__name__} needs K >= {self.min_samples} sampled trajectories at "
                f"{self.samples_key!r}, got K={k} (shape {tuple(samples.shape)})."
            )
        divergence = samples_divergence(samples)
        return samples[..., 0, :, :], self.select(divergence), divergence

    def _gate(self, tensordict: TensorDictBase) -> TensorDictBase:
        samples = tensordict.get(self.samples_key, None)
        if samples is None:
            raise KeyError(
                f"{type(self).__name__} expected the policy's sampled trajectories at "
                f"{self.samples_key!r}; available keys: {list(tensordict.keys(True, True))}."
            )
        chunk, exec_len, divergence = self.decide(samples)
        tensordict.set(self.chunk_key, chunk)
        tensordict.set(self.exec_len_key, exec_len)
        tensordict.set(self.divergence_key, divergence)
        return tensordict

    # -- after the policy ---------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._gate(tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # Observations pass through untouched: the strategy acts on the policy output.
        return next_tensordict

    # -- inside the env stack ------------------------------------------------------------------
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self._gate(tensordict)
        # Reported at the root too, so an outer step that the env skips (every env already
        # done) still carries them into "next" (TransformedEnv copies root entries there).
        tensordict.set(keys.EXEC_REQUESTED, tensordict.get(self.exec_len_key))
        tensordict.set(keys.EXEC_DIVERGENCE, tensordict.get(self.divergence_key))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(keys.EXEC_REQUESTED, tensordict.get(keys.EXEC_REQUESTED))
        next_tensordict.set(keys.EXEC_DIVERGENCE, tensordict.get(keys.EXEC_DIVERGENCE))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        # No chunk has run yet: report zeros, so reset and step outputs share their keys.
        empty = Composite(shape=tensordict_reset.batch_size, device=tensordict_reset.device)
        return tensordict_reset.update(self.transform_observation_spec(empty).zero())

    def _chunk_spec(self, action_spec: Composite) -> TensorSpec:
        if self.chunk_key not in action_spec.keys(True, True):
            raise KeyError(
                f"{type(self).__name__} in an env stack needs a chunk action {self.chunk_key!r} "
                "below it: append a ChunkExecutor before the strategy, e.g. "
                "Compose(ChunkExecutor(horizon=H), TDHDTransform(...))."
            )
        return action_spec[self.chunk_key]

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        action_spec = input_spec["full_action_spec"]
        chunk_spec = self._chunk_spec(action_spec)
        ndim = input_spec.ndim
        samples_spec = chunk_spec.clone().unsqueeze(ndim)
        shape = list(samples_spec.shape)
        shape[ndim] = self.num_samples
        action_spec[self.samples_key] = samples_spec.expand(shape)
        del action_spec[self.chunk_key]
        if self.exec_len_key in action_spec.keys(True, True):
            del action_spec[self.exec_len_key]
        input_spec["full_action_spec"] = action_spec
        return input_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        chunk_spec = self._chunk_spec(self.parent.full_action_spec)
        batch = observation_spec.shape
        horizon = chunk_spec.shape[-2]
        # 0 before the first chunk (reset).
        observation_spec[keys.EXEC_REQUESTED] = Bounded(
            0, horizon, shape=batch, dtype=torch.int64, device=chunk_spec.device
        )
        observation_spec[keys.EXEC_DIVERGENCE] = Unbounded(
            shape=(*batch, horizon), dtype=chunk_spec.dtype, device=chunk_spec.device
        )
        return observation_spec
