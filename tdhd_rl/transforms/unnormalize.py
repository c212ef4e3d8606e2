"""Map a chunk from the policy's normalized action space to the env's, after the strategy."""
from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from tdhd_rl import keys
from tdhd_rl.modules.normalization import stats_group

__all__ = ["UnnormalizeChunk"]


class UnnormalizeChunk(Transform):
    """Unnormalize ``("vla_action", "chunk")`` with the policy's action normalizer.

    The divergence is measured in the normalized space (the paper's L2 "without dimensional
    weighting"), so this runs after the strategy: after the policy as
    ``TensorDictSequential(policy, TDHDTransform(...), UnnormalizeChunk(normalizer))``, or in the
    env stack between the executor and the strategy:
    ``Compose(ChunkExecutor(horizon=H), UnnormalizeChunk(normalizer), TDHDTransform(...))``.

    A policy trained with delta actions (``PolicyConfig.delta_action_dims``) predicts some dims
    relative to the state it observed (or to the tracked object state, ``delta_reference="object"``,
    or to its own estimate of it, ``"estimate"``); ``action_frame`` adds that reference (read at
    ``state_key`` / ``tracked_key`` / ``estimate_key`` from the same tensordict, the observation
    the chunk was predicted from and the policy's output) back, so the executed chunk is absolute
    either way.

    Args:
        normalizer: a :class:`tdhd_rl.modules.normalization.Normalizer` (``policy.action_normalizer``).

    Keyword Args:
        action_frame: a :class:`tdhd_rl.modules.normalization.ActionFrame` (``policy.action_frame``);
            None for absolute actions. ``policy.unnormalizer()`` passes both.
        instructions: with per-stage statistics (``PolicyConfig.stage_stats``), the instruction of
            each statistics row (``config.stats_instructions``): each chunk is unnormalized with
            the row of the instruction in its tensordict.
        state_key: where the observed state is. Defaults to ``("observation", "state")``.
        tracked_key: where the tracked object state is. Defaults to ``("observation", "tracked")``.
        estimate_key: where the policy's object estimate is. Defaults to ``("vla_action", "object_estimate")``.
    """

    def __init__(self, normalizer, *, action_frame=None, instructions=(), chunk_key: NestedKey = keys.CHUNK,
                 state_key: NestedKey = keys.STATE, tracked_key: NestedKey = keys.TRACKED,
                 estimate_key: NestedKey = keys.OBJECT_ESTIMATE):
        super().__init__()
        self.normalizer = normalizer
        self.instructions = tuple(instructions)
        if bool(self.instructions) != bool(getattr(normalizer, "groups", 0)):
            raise ValueError(f"UnnormalizeChunk: a normalizer with {getattr(normalizer, 'groups', 0)} per-stage statistics "
                             f"and {len(self.instructions)} instructions to select them; pass the policy's "
                             "config.stats_instructions (policy.unnormalizer() does).")
        self.action_frame = action_frame
        self.chunk_key = chunk_key
        self.state_key = state_key
        self.tracked_key = tracked_key
        self.estimate_key = estimate_key

    def _reference(self, tensordict: TensorDictBase):
        if self.action_frame is None or self.action_frame.is_absolute:
            return None
        reference = self.action_frame.reference
        key = {"state": self.state_key, "object": self.tracked_key, "estimate": self.estimate_key}[reference]
        ref = tensordict.get(key, None)
        if ref is None:
            what = "the policy's object estimate of the same call" if reference == "estimate" else f"the observed {reference}"
            raise KeyError(f"UnnormalizeChunk: the policy predicts actions relative to the {reference}; it needs {what} at {key!r}.")
        return ref

    def to_env_space(self, chunk, tensordict: TensorDictBase):
        """A chunk ``[*B, (K,) H, A]`` in the policy's normalized (relative) space -> absolute
        env actions, against the observation in ``tensordict`` (the one it was predicted from)."""
        chunk = self.normalizer.unnormalize(chunk, self._group(tensordict))
        ref = self._reference(tensordict)
        return chunk if ref is None else self.action_frame.to_absolute(chunk, ref, ref)

    def to_policy_space(self, chunk, tensordict: TensorDictBase):
        """The inverse of :meth:`to_env_space`: absolute env actions ``[*B, (K,) H, A]`` (e.g. a
        previous chunk's remaining actions) -> the policy's normalized space, relative to the
        observation in ``tensordict``."""
        ref = self._reference(tensordict)
        chunk = chunk if ref is None else self.action_frame.to_delta(chunk, ref, ref)
        return self.normalizer.normalize(chunk, self._group(tensordict))

    def _group(self, tensordict: TensorDictBase):
        return stats_group(tensordict, self.instructions, where="UnnormalizeChunk")

    def _unnormalize(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = tensordict.get(self.chunk_key, None)
        if chunk is None:
            raise KeyError(f"UnnormalizeChunk expected a chunk at {self.chunk_key!r}.")
        tensordict.set(self.chunk_key, self.to_env_space(chunk, tensordict))
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._unnormalize(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._unnormalize(tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset
