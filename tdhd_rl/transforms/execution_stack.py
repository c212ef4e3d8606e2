"""One place that ties a chunk policy to a horizon strategy, on the env side or the policy side.

- :func:`execution_stack`: the transforms that go into the env,
  ``Compose(ChunkExecutor, policy.unnormalizer(), strategy)``; the policy then runs as the
  collector's (or ``env.rollout``'s) policy and the env executes what the strategy picked.
- :func:`batched_execution_env`: the same over a batch of envs, with the executor inside each env
  (the batched env's per-step machinery then runs once per chunk): what evaluation uses.
- :func:`gated_policy`: ``TensorDictSequential(policy, strategy, policy.unnormalizer())``, one
  module from observation to an executable chunk, for code that steps an env itself.

All configure the policy for the strategy (:func:`configure_policy`): the number of samples it
draws (``policy.set_num_samples(strategy.num_samples)``) and the optional outputs the strategy
reads beside them (``policy.set_extra_outputs(strategy.policy_outputs)``, e.g. the sampler's
clean estimates for :class:`~tdhd_rl.transforms.DenoisingSpreadGate`). A policy here is
anything with a chunk length ``horizon``, ``set_num_samples(k)`` and ``unnormalizer()`` (None
when its chunks are already in the env's units, as :class:`~tdhd_rl.testing.StandInChunkPolicy`'s
are), and ``set_extra_outputs(keys)`` where a strategy reads more than the samples:
:class:`~tdhd_rl.modules.FlowMatchingPolicy` and the stand-in both are.
"""
from __future__ import annotations

import functools

from tensordict.nn import TensorDictSequential
from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv

from tdhd_rl import keys
from tdhd_rl.transforms.chunk_executor import ChunkExecutor
from tdhd_rl.transforms.jaw_hold import JawClosureHold
from tdhd_rl.transforms.rtc import RealTimeChunking
from tdhd_rl.transforms.strategy import HorizonStrategy

__all__ = ["batched_execution_env", "checkpoint_chunk_policy", "configure_policy", "execution_stack", "gated_policy"]


def _check_jaw_hold(jaw_hold) -> None:
    if jaw_hold is not None and not isinstance(jaw_hold, JawClosureHold):
        raise TypeError(f"jaw_hold must be a JawClosureHold transform or None, got {type(jaw_hold).__name__}.")


def _check(strategy) -> None:
    if not isinstance(strategy, HorizonStrategy):
        raise TypeError(
            f"strategy must be a HorizonStrategy (TDHDTransform, FixedHorizon, AgreementGate, DenoisingSpreadGate, "
            f"TemporalEnsemble), got {type(strategy).__name__}."
        )


def configure_policy(policy, strategy: HorizonStrategy):
    """Set what ``policy`` samples and writes to what ``strategy`` reads; returns the policy.

    ``policy.set_num_samples(strategy.num_samples)``, and ``policy.set_extra_outputs(
    strategy.policy_outputs)`` (empty for most strategies: a policy set up for one strategy stops
    writing another's extras).
    """
    _check(strategy)
    extra = tuple(strategy.policy_outputs)
    set_extra = getattr(policy, "set_extra_outputs", None)
    if set_extra is None:
        if extra:
            raise TypeError(
                f"{type(strategy).__name__} reads {list(extra)} beside the samples, but {type(policy).__name__} has no "
                f"set_extra_outputs(keys) to be asked for them."
            )
    else:
        set_extra(extra)
    policy.set_num_samples(strategy.num_samples)
    return policy


def _unnormalizers(policy, strategy: HorizonStrategy) -> tuple[list, list]:
    """The policy's unnormalizer, before or after the strategy: a strategy that measures the
    samples reads them normalized (the unnormalizer maps its chunk after it); one that mixes
    chunks predicted from different observations (:attr:`HorizonStrategy.combines_chunks`) reads
    the samples in the env's units, each made absolute against the observation it was predicted
    from (``chunk_key=("vla_action", "samples")``), so relative actions (delta or object frame)
    average correctly (for absolute ones the two orders agree: the normalization is affine)."""
    unnormalize = policy.unnormalizer()
    if unnormalize is None:
        return [], []
    if strategy.combines_chunks:
        unnormalize.chunk_key = keys.SAMPLES
        return [unnormalize], []
    return [], [unnormalize]


def _stack_parts(policy, strategy: HorizonStrategy, *, hold_steps: int, latency: str,
                 rtc: RealTimeChunking | None, trace: bool, jaw_hold: JawClosureHold | None = None) -> tuple[dict, list]:
    """The executor's arguments and the transforms above it (jaw hold, unnormalizers, strategy,
    RTC), with the policy configured for them."""
    _check_jaw_hold(jaw_hold)
    if rtc is not None and not isinstance(rtc, RealTimeChunking):
        raise TypeError(f"rtc must be a RealTimeChunking transform or None, got {type(rtc).__name__}.")
    if rtc is not None and latency != "concurrent":
        raise ValueError(
            f"real-time chunking inpaints the next chunk against the actions the arm keeps executing meanwhile: it "
            f"needs latency='concurrent', got latency={latency!r}."
        )
    executor = dict(horizon=policy.horizon, hold_steps=hold_steps, latency=latency, trace=trace)
    ChunkExecutor(**executor)  # its arguments are checked before anything else changes
    configure_policy(policy, strategy)
    set_guidance = getattr(policy, "set_inpainting_guidance", None)
    if rtc is not None:
        if set_guidance is None:
            raise TypeError(f"real-time chunking needs a policy with set_inpainting_guidance(beta); "
                            f"{type(policy).__name__} has none.")
        set_guidance(rtc.max_guidance_weight)
        rtc.unnormalizer = policy.unnormalizer()
    elif set_guidance is not None:
        set_guidance(None)
    before, after = _unnormalizers(policy, strategy)
    # Compose's inverse runs last to first: (unnormalize the samples,) strategy, (unnormalize the chunk,)
    # (jaw hold,) executor; observations run first to last: the executor reports what runs next, RTC
    # turns it into the guidance
    return executor, [*([jaw_hold] if jaw_hold is not None else []), *after, strategy, *before,
                      *([rtc] if rtc is not None else [])]


def execution_stack(policy, strategy: HorizonStrategy, *, hold_steps: int = 0, latency: str = "hold",
                    rtc: RealTimeChunking | None = None, trace: bool = False,
                    jaw_hold: JawClosureHold | None = None) -> Compose:
    """``Compose(ChunkExecutor(horizon=policy.horizon, hold_steps=...), policy.unnormalizer(), strategy)``.

    Goes into the env (``TransformedEnv(env, execution_stack(policy, strategy))``): the strategy
    reads the policy's samples (normalized), the unnormalizer maps the chunk to the env's
    units, the executor steps the env ``exec_len`` times per env. Sets the policy's number of
    samples to ``strategy.num_samples`` and its extra outputs to the strategy's
    (:func:`configure_policy`).

    Keyword Args:
        hold_steps (int): inference latency in control steps (:class:`ChunkExecutor`).
        latency (str): what the arm does meanwhile, ``"hold"`` or ``"concurrent"`` (keep executing
            the running chunk; :class:`ChunkExecutor`).
        rtc (RealTimeChunking, optional): real-time chunking on top of any strategy: appended to
            the stack with the policy's unnormalizer, and the policy's sampler set to inpaint
            (``policy.set_inpainting_guidance(rtc.max_guidance_weight)``). Needs
            ``latency="concurrent"``. None (default): no guidance (and the policy's turned off).
        trace (bool): keep the executor's per-step trace.
        jaw_hold (JawClosureHold, optional): closing jaw commands held for a whole closure, on the
            chunk in the env's units (after the unnormalizer, before the executor). None
            (default): the chunk's jaw commands as the strategy picked them.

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
    executor, above = _stack_parts(policy, strategy, hold_steps=hold_steps, latency=latency, rtc=rtc, trace=trace,
                                   jaw_hold=jaw_hold)
    return Compose(ChunkExecutor(**executor), *above)


def batched_execution_env(makers, policy, strategy: HorizonStrategy, *, parallel: bool = False, hold_steps: int = 0,
                          latency: str = "hold", rtc: RealTimeChunking | None = None,
                          trace: bool = False, jaw_hold: JawClosureHold | None = None) -> TransformedEnv:
    """The execution stack over a batch of envs, with the executor inside each env:
    ``TransformedEnv(SerialEnv(n, [TransformedEnv(make(), ChunkExecutor) ...]), Compose(unnormalizer,
    strategy, ...))``.

    The same rollouts as ``TransformedEnv(SerialEnv(n, makers), execution_stack(...))`` (one
    outer step executes each env's chunk; the strategy, the unnormalizer and real-time chunking
    run on the whole batch), but the batched env's own machinery (splitting the tensordict per
    env, its shared buffers, ``step_mdp``) runs once per chunk instead of once per control step,
    and with ``parallel=True`` (:class:`~torchrl.envs.ParallelEnv`) each worker process executes
    its whole chunk without a round trip per control step. Each env gets its own executor (its
    latency state is per env anyway).

    Args:
        makers (list of callables): one per env, each returning an (unbatched) env.
        policy, strategy: as for :func:`execution_stack`.

    Keyword Args:
        parallel (bool): :class:`~torchrl.envs.ParallelEnv` (one process per env) instead of
            :class:`~torchrl.envs.SerialEnv`. Defaults to False.
        hold_steps, latency, rtc, trace, jaw_hold: as for :func:`execution_stack`.

    Example:
        >>> import functools
        >>> from tdhd_rl.testing import MockDualArmEnv, StandInChunkPolicy
        >>> from tdhd_rl.transforms import TDHDTransform
        >>> policy = StandInChunkPolicy(horizon=50, seed=0)
        >>> makers = [functools.partial(MockDualArmEnv, seed=i) for i in range(2)]
        >>> env = batched_execution_env(makers, policy, TDHDTransform())
        >>> env.rollout(3, policy, break_when_any_done=False)["next", "exec", "exec_len"].shape
        torch.Size([2, 3])
    """
    makers = list(makers)
    if not makers:
        raise ValueError("batched_execution_env needs at least one env maker, got none.")
    executor, above = _stack_parts(policy, strategy, hold_steps=hold_steps, latency=latency, rtc=rtc, trace=trace,
                                   jaw_hold=jaw_hold)
    workers = [functools.partial(_executing_env, make, executor) for make in makers]
    base = (ParallelEnv if parallel else SerialEnv)(len(workers), workers)
    return TransformedEnv(base, Compose(*above))


def _executing_env(make, executor: dict):
    """One env of :func:`batched_execution_env`: ``make()`` under its own :class:`ChunkExecutor`
    (module level, so that :class:`~torchrl.envs.ParallelEnv` can send it to a worker)."""
    # a maker that returns a TransformedEnv (the video recorder) gets the executor appended to its transforms
    return TransformedEnv(make(), ChunkExecutor(**executor), auto_unwrap=True)


def gated_policy(policy, strategy: HorizonStrategy, *, jaw_hold: JawClosureHold | None = None) -> TensorDictSequential:
    """``TensorDictSequential(policy, strategy, policy.unnormalizer()[, jaw_hold])``: observations
    in, the chunk to execute (``("vla_action", "chunk")``, env units) and its length
    (``("vla_action", "exec_len")``) out. Configures the policy for the strategy
    (:func:`configure_policy`); ``jaw_hold`` as for :func:`execution_stack`.

    Example:
        >>> from tdhd_rl.language import InstructionTokenizer
        >>> from tdhd_rl.modules import make_policy
        >>> from tdhd_rl.transforms import FixedHorizon
        >>> policy = make_policy(tokenizer=InstructionTokenizer(["reach the needle"]), seed=0)
        >>> actor = gated_policy(policy, FixedHorizon(10))  # K = 1, first 10 steps
    """
    _check_jaw_hold(jaw_hold)
    configure_policy(policy, strategy)
    before, after = _unnormalizers(policy, strategy)
    return TensorDictSequential(policy, *before, strategy, *after, *([jaw_hold] if jaw_hold is not None else []))


@functools.lru_cache(maxsize=4)
def checkpoint_chunk_policy(checkpoint: str, execute: int) -> TensorDictSequential:
    """The policy saved at ``checkpoint`` as a chunk policy at a fixed horizon: one sample per
    chunk, its first ``execute`` steps, unnormalized to absolute TCP targets in the env's units
    (:func:`gated_policy`); what :class:`~tdhd_rl.envs.PolicyTakeover` drives with (collect's and
    pretrain's ``takeover.checkpoint``). One instance per process and ``(checkpoint, execute)``."""
    from tdhd_rl.modules import load_policy
    from tdhd_rl.transforms.fixed_horizon import FixedHorizon

    return gated_policy(load_policy(str(checkpoint)).eval(), FixedHorizon(int(execute), num_samples=1))
