"""Map a chunk from the policy's normalized action space to the env's, after the strategy."""
from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from tdhd_rl import keys

__all__ = ["UnnormalizeChunk"]


class UnnormalizeChunk(Transform):
    """Unnormalize ``("vla_action", "chunk")`` with the policy's action normalizer.

    The divergence is measured in the normalized space (the paper's L2 "without dimensional
    weighting"), so this runs after the strategy: after the policy as
    ``TensorDictSequential(policy, TDHDTransform(...), UnnormalizeChunk(normalizer))``, or in the
    env stack between the executor and the strategy:
    ``Compose(ChunkExecutor(horizon=H), UnnormalizeChunk(normalizer), TDHDTransform(...))``.

    Args:
        normalizer: a :class:`tdhd_rl.modules.normalization.Normalizer` (``policy.action_normalizer``).
    """

    def __init__(self, normalizer, *, chunk_key: NestedKey = keys.CHUNK):
        super().__init__()
        self.normalizer = normalizer
        self.chunk_key = chunk_key

    def _unnormalize(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = tensordict.get(self.chunk_key, None)
        if chunk is None:
            raise KeyError(f"UnnormalizeChunk expected a chunk at {self.chunk_key!r}.")
        tensordict.set(self.chunk_key, self.normalizer.unnormalize(chunk))
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._unnormalize(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._unnormalize(tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset
