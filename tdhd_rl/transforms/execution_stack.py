"""One place that ties a chunk policy to a horizon strategy, on the env side or the policy side.

- :func:`execution_stack`: the transforms that go into the env,
  ``Compose(ChunkExecutor, policy.unnormalizer(), strategy)``; the policy then runs as the
  collector's (or ``env.rollout``'s) policy and the env executes what the strategy picked.
- :func:`gated_policy`: ``TensorDictSequential(policy, strategy, policy.unnormalizer())``, one
  module from observation to an executable chunk, for code that steps an env itself.

Both set the number of samples the policy draws to what the strategy needs
(``policy.set_num_samples(strategy.num_samples)``). A policy here is anything with a chunk
length ``horizon``, ``set_num_samples(k)`` and ``unnormalizer()`` (None when its chunks are
already in the env's units, as :class:`~tdhd_rl.testing.StandInChunkPolicy`'s are):
:class:`~tdhd_rl.modules.FlowMatchingPolicy` and the stand-in both are.
"""
from __future__ import annotations

from tensordict.nn import TensorDictSequential
from torchrl.envs import Compose

from tdhd_rl.transforms.chunk_executor import ChunkExecutor
from tdhd_rl.transforms.strategy import HorizonStrategy

__all__ = ["execution_stack", "gated_policy"]


def _check(strategy) -> None:
    if not isinstance(strategy, HorizonStrategy):
        raise TypeError(f"strategy must be a HorizonStrategy (TDHDTransform, FixedHorizon), got {type(strategy).__name__}.")


def execution_stack(policy, strategy: HorizonStrategy, *, hold_steps: int = 0, trace: bool = False) -> Compose:
    """``Compose(ChunkExecutor(horizon=policy.horizon, hold_steps=...), policy.unnormalizer(), strategy)``.

    Goes into the env (``TransformedEnv(env, execution_stack(policy, strategy))``): the strategy
    reads the policy's samples (normalized), the unnormalizer maps the chunk to the env's
    units, the executor steps the env ``exec_len`` times per env. Sets the policy's number of
    samples to ``strategy.num_samples``.

    Keyword Args:
        hold_steps (int): inference latency in control steps (:class:`ChunkExecutor`).
        trace (bool): keep the executor's per-step trace.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> from tdhd_rl.testing import MockDualArmEnv, StandInChunkPolicy
        >>> from tdhd_rl.transforms import TDHDTransform
        >>> policy = StandInChunkPolicy(horizon=50, seed=0)
        >>> env = TransformedEnv(MockDualArmEnv(batch_size=[2], seed=0), execution_stack(policy, TDHDTransform()))
        >>> rollout = env.rollout(3, policy, break_when_any_done=False)
        >>> rollout["next", "exec", "exec_len"].shape
        torch.Size([2, 3])
    """
    _check(strategy)
    policy.set_num_samples(strategy.num_samples)
    unnormalize = policy.unnormalizer()
    return Compose(
        ChunkExecutor(horizon=policy.horizon, hold_steps=hold_steps, trace=trace),
        *([] if unnormalize is None else [unnormalize]),
        strategy,
    )


def gated_policy(policy, strategy: HorizonStrategy) -> TensorDictSequential:
    """``TensorDictSequential(policy, strategy, policy.unnormalizer())``: observations in, the
    chunk to execute (``("vla_action", "chunk")``, env units) and its length
    (``("vla_action", "exec_len")``) out. Sets the policy's number of samples to
    ``strategy.num_samples``.

    Example:
        >>> from tdhd_rl.language import InstructionTokenizer
        >>> from tdhd_rl.modules import make_policy
        >>> from tdhd_rl.transforms import FixedHorizon
        >>> policy = make_policy(tokenizer=InstructionTokenizer(["reach the needle"]), seed=0)
        >>> actor = gated_policy(policy, FixedHorizon(10))  # K = 1, first 10 steps
    """
    _check(strategy)
    policy.set_num_samples(strategy.num_samples)
    unnormalize = policy.unnormalizer()
    return TensorDictSequential(policy, strategy, *([] if unnormalize is None else [unnormalize]))
