"""Hold a closing jaw command for as many steps as the rate-limited jaw needs to close."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from tdhd_rl import keys
from tdhd_rl._validation import check_int

__all__ = ["JawClosureHold", "hold_closures"]


def hold_closures(chunk: torch.Tensor, dims, steps: int, threshold: float, closed: float) -> torch.Tensor:
    """``chunk`` ``[..., H, A]`` with every jaw command (each of the action ``dims``) below
    ``threshold`` extended to a closure of ``steps`` steps: that step and the next ``steps - 1``
    of the chunk command ``closed``. A new tensor; the chunk's other dims are unchanged.

    >>> c = torch.tensor([[0.5], [0.0], [0.5], [0.5], [0.5], [0.1]])
    >>> hold_closures(c, [0], steps=3, threshold=0.25, closed=0.0)[:, 0].tolist()
    [0.5, 0.0, 0.0, 0.0, 0.5, 0.0]
    """
    out = chunk.clone()
    for d in dims:
        closing = chunk[..., d] < threshold  # [..., H]
        held = closing.clone()
        for lag in range(1, min(steps, closing.shape[-1])):
            held[..., lag:] |= closing[..., :-lag]
        out[..., d] = torch.where(held, torch.as_tensor(closed, dtype=chunk.dtype, device=chunk.device), chunk[..., d])
    return out


class JawClosureHold(Transform):
    """Turn each closing jaw command of the chunk to execute into a whole closure.

    The arms' jaws are rate-limited (``SceneConfig.max_jaw_speed``, 4 rad/s: 0.13 rad a 30 Hz
    step, so the target of an open jaw, 0.55 rad, needs at least four steps of closing commands
    to reach shut, the motor following behind), and the tissue scene cuts only at a closure that
    shuts the blades. The scripted experts hold a closure until it completes; a policy's chunk
    often does not (a command below ``threshold`` for one step, then open again: the jaw's
    target moves a quarter of the way and the blades close on nothing;
    docs/results.md). This transform makes the jaw command an event: in the chunk at
    ``("vla_action", "chunk")`` ``[*B, H, A]`` (env units, after the unnormalizer) a command of
    any of the jaw ``dims`` below ``threshold`` and the ``steps - 1`` after it command
    ``closed`` (:func:`hold_closures`). A closure that starts near the end of what a strategy
    executes is not carried into the next chunk.

    It goes where the unnormalizer's output goes: after it in a policy-side
    ``TensorDictSequential`` (``forward``), or in the env stack right above the
    :class:`~tdhd_rl.transforms.ChunkExecutor` (the inverse direction;
    ``execution_stack(..., jaw_hold=...)``). An explicit layer, so it reports what it changed:
    :attr:`extended` counts the opening jaw commands it turned into closing ones among each
    chunk's executed steps (the first ``("vla_action", "exec_len")``, all H where no length is
    there yet) over all calls, :attr:`chunks` the chunks it saw, :attr:`executed` the executed
    steps (per jaw dim: ``extended`` is at most ``len(dims) * executed``). Closing commands it
    only sets to ``closed`` are not counted.

    Args:
        steps (int): the closure's length in control steps, >= 1 (1: only the commands already
            closing are set to ``closed``).
        dims (sequence of int, optional): the action dims that are jaw commands. Defaults to
            :data:`~tdhd_rl.envs.ACTION_LAYOUT`'s ``left_jaw`` and ``right_jaw``.
        threshold (float, optional): a jaw command below it closes. Defaults to the envs'
            ``JAW_MIDDLE`` (``tdhd_rl.envs.tasks.motion``).
        closed (float, optional): the command a held closure sends. Defaults to ``JAW_CLOSED``.

    Example:
        >>> from tensordict import TensorDict
        >>> hold = JawClosureHold(3, dims=[0], threshold=0.25, closed=0.0)
        >>> td = TensorDict({("vla_action", "chunk"): torch.tensor([[[0.5], [0.1], [0.5], [0.5]]])}, [1])
        >>> hold(td)["vla_action", "chunk"][0, :, 0].tolist()
        [0.5, 0.0, 0.0, 0.0]
        >>> hold.extended, hold.executed
        (2, 4)
    """

    def __init__(self, steps: int, *, dims=None, threshold: float | None = None, closed: float | None = None,
                 chunk_key: NestedKey = keys.CHUNK, exec_len_key: NestedKey = keys.EXEC_LEN):
        super().__init__()
        from tdhd_rl.envs.tasks.motion import JAW_CLOSED, JAW_MIDDLE
        from tdhd_rl.envs.tasks.spec import ACTION_LAYOUT, layout_start

        dims = [layout_start(ACTION_LAYOUT, f"{arm}_jaw") for arm in ("left", "right")] if dims is None else dims
        threshold = JAW_MIDDLE if threshold is None else threshold
        closed = JAW_CLOSED if closed is None else closed
        self.steps = check_int("jaw_hold steps", steps, minimum=1)
        self.dims = [check_int("jaw_hold dim", d, minimum=0) for d in dims]
        if not self.dims:
            raise ValueError("JawClosureHold needs at least one jaw dim, got none.")
        if not float(closed) < float(threshold):
            raise ValueError(f"JawClosureHold: the closed command {closed!r} must be below the threshold {threshold!r}.")
        self.threshold, self.closed = float(threshold), float(closed)
        self.chunk_key, self.exec_len_key = chunk_key, exec_len_key
        self.extended = self.chunks = self.executed = 0

    def _hold(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = tensordict.get(self.chunk_key, None)
        if chunk is None:
            raise KeyError(f"JawClosureHold expected the chunk to execute at {self.chunk_key!r}.")
        if max(self.dims) >= chunk.shape[-1]:
            raise ValueError(f"JawClosureHold: jaw dims {self.dims} do not fit a chunk of {chunk.shape[-1]} action dims.")
        held = hold_closures(chunk, self.dims, self.steps, self.threshold, self.closed)
        horizon = chunk.shape[-2]
        exec_len = tensordict.get(self.exec_len_key, None)
        executed = torch.ones(chunk.shape[:-1], dtype=torch.bool, device=chunk.device)
        if exec_len is not None:
            executed = torch.arange(horizon, device=chunk.device) < exec_len.reshape(*exec_len.shape, 1).to(chunk.device)
        # opening commands the hold turned into closing ones (closing ones it only sets to ``closed``)
        extended = (chunk[..., self.dims] >= self.threshold) & (held[..., self.dims] < self.threshold)
        self.extended += int((extended & executed.unsqueeze(-1)).sum())
        self.executed += int(executed.sum())
        self.chunks += int(executed[..., 0].numel())
        tensordict.set(self.chunk_key, held)
        return tensordict

    def report(self) -> dict:
        """What the hold did: ``steps``, and the counts of chunks, executed steps and opening jaw
        commands it turned into closing ones (:attr:`extended`), for metrics."""
        return {"steps": self.steps, "chunks": self.chunks, "executed_steps": self.executed, "extended_commands": self.extended}

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._hold(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._hold(tensordict)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset
