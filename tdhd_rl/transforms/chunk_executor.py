"""Execute a per-env number of leading actions of an action chunk inside one TorchRL step."""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from tdhd_rl import keys
from tdhd_rl._validation import check_int

__all__ = ["LATENCIES", "ChunkExecutor"]

#: the latency models of :class:`ChunkExecutor` (what the arm does while the next chunk is computed)
LATENCIES = ("hold", "concurrent")


class ChunkExecutor(Transform):
    """Step the base env ``exec_len[b]`` times per env ``b`` with the leading actions of a chunk.

    The env below takes one action per step; the transformed env takes a whole chunk
    ``("vla_action", "chunk")`` ``[*B, H, A]`` plus ``("vla_action", "exec_len")`` int64 ``[*B]``
    (written by a strategy: :class:`~tdhd_rl.transforms.TDHDTransform`,
    :class:`~tdhd_rl.transforms.FixedHorizon`). One outer step executes, for every env of a batch
    (vectorized, :class:`~torchrl.envs.SerialEnv`, :class:`~torchrl.envs.ParallelEnv`), its own
    number of actions, so envs that replan sooner do not wait for envs that commit longer:

    - an env stops early on its own done (later actions of its chunk are dropped);
    - rewards are summed over the executed steps; every success entry (``("success", <stage>)``
      by default, any boolean leaf under ``"success"``) and every safety flag (``("safety",
      <flag>)``: a chunk reports a clamp when any of its steps was clamped) is OR-ed over them;
    - ``("exec", "steps")`` reports how many actions each env actually executed;
    - with ``trace=True``, ``("exec", "trace", ...)`` ``[*B, H, ...]`` keeps the per-step
      action, reward, success entries and a ``valid`` mask, for evaluation;
    - when the env below declares ``"render_observation"`` in its state spec, it is set to True
      only on each env's last requested step, so cameras render where an observation is needed
      (envs without that entry render every step and work all the same);
    - a chunk of the wrong shape, a non-integer or out-of-range length, or a non-finite action
      among the ones to execute raises before anything reaches the env.

    Envs that are done or finished their chunk are masked with TorchRL's ``"_step"`` partial-step
    entry; batched envs honour it natively, a vectorized env must honour it in its ``_step`` (as
    :class:`~tdhd_rl.testing.MockDualArmEnv` does).

    Why not :class:`~torchrl.envs.transforms.MultiAction`: it executes one chunk length for the
    whole batch, and its step loop fixes each step's partial-step mask before the action is
    written, so a per-env length cannot be expressed through it. This class keeps its contract
    (same chunk key, same partial-step and done handling, last step executed by the outer
    ``env.step``) and adds the per-env length.

    Args:
        horizon (int): chunk length H, so that the specs are static (``check_env_specs``).

    Keyword Args:
        hold_steps (int): inference latency, in control steps: at every chunk boundary the arm
            holds its last command this many steps before the new chunk starts (the first chunk
            of an episode holds its own first action), as a real arm waits for the policy.
            ``("exec", "steps")`` counts them (task time), ``("exec", "held")`` reports them.
            Defaults to 0.
        latency (str): what the arm does during those ``d = hold_steps`` steps of inference:
            ``"hold"`` (default) holds its last command, then the new chunk starts at its action
            0; ``"concurrent"`` keeps executing the previous chunk's next ``d`` actions (its last
            action repeated where it runs out), and the new chunk, predicted from the observation
            taken when inference started, takes over at its action ``d``: env ``b`` executes
            ``max(exec_len[b], d)`` steps, the first ``d`` of them carried over
            (``("exec", "carried")``), where ``exec_len`` counts in the new chunk's steps. An
            episode's first chunk has no previous one and holds its first action ``d`` steps, as
            with ``"hold"``. The outer step then reports what the arm will execute next,
            ``("exec", "remaining")`` ``[*B, H, A]`` with ``("exec", "remaining_len")`` and
            ``("exec", "next_carry")`` (what :class:`~tdhd_rl.transforms.RealTimeChunking`
            reads).
        trace (bool): keep the per-step trace. Defaults to False.
        success_keys (list of NestedKey, optional): boolean entries to OR over the executed
            steps (and to trace). Defaults to every boolean observation leaf under ``"success"``
            and ``"safety"``.
        action_key, chunk_key, exec_len_key: the keys (:mod:`tdhd_rl.keys`).

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from tdhd_rl.testing import MockDualArmEnv
        >>> env = TransformedEnv(MockDualArmEnv(batch_size=[2]), ChunkExecutor(horizon=8))
        >>> td = env.reset()
        >>> td["vla_action", "chunk"] = torch.zeros(2, 8, 14)
        >>> td["vla_action", "exec_len"] = torch.tensor([3, 8])
        >>> env.step(td)["next", "exec", "steps"]
        tensor([3, 8])
    """

    def __init__(
        self,
        horizon: int,
        *,
        hold_steps: int = 0,
        latency: str = "hold",
        trace: bool = False,
        success_keys: list[NestedKey] | None = None,
        action_key: NestedKey = keys.ACTION,
        chunk_key: NestedKey = keys.CHUNK,
        exec_len_key: NestedKey = keys.EXEC_LEN,
    ):
        horizon = check_int("horizon", horizon, minimum=1)
        hold_steps = check_int("hold_steps", hold_steps, minimum=0)
        if latency not in LATENCIES:
            raise ValueError(f"latency must be one of {LATENCIES}, got {latency!r}.")
        if latency == "concurrent" and hold_steps > horizon:
            raise ValueError(
                f"latency='concurrent' carries the previous chunk's next hold_steps actions into a chunk of "
                f"horizon={horizon} steps: hold_steps must be <= {horizon}, got {hold_steps}."
            )
        super().__init__()
        self.horizon = horizon
        self.hold_steps = hold_steps
        self.latency = latency
        # latency="concurrent": per env, the chunk being executed (as sent, env units) and the index
        # in it of its next action (buffers too; _has_last says whether there is one)
        self.register_buffer("_prev_chunk", None, persistent=False)
        self.register_buffer("_prev_pos", None, persistent=False)
        self._carry: torch.Tensor | None = None  # per env, whether this chunk carries the previous one's actions
        # per env: the last command sent and whether there is one, as buffers so that
        # env.to(device) moves them (non-persistent: episode state, not a setting)
        self.register_buffer("_last_action", None, persistent=False)
        self.register_buffer("_has_last", None, persistent=False)
        self._sequence: torch.Tensor | None = None  # the actions of the chunk being executed
        self.trace = bool(trace)
        self._success_keys = None if success_keys is None else list(success_keys)
        self.action_key = action_key
        self.chunk_key = chunk_key
        self.exec_len_key = exec_len_key
        self._state: dict | None = None
        self._final: tuple | None = None
        self._sent: torch.Tensor | None = None  # the chunk as the strategy sent it (latency="concurrent")

    # -- keys of the env below ----------------------------------------------------------------
    @property
    def success_keys(self) -> list[NestedKey]:
        if self._success_keys is None:
            spec = self.parent.full_observation_spec
            found = []
            for key in spec.keys(True, True):
                path = (key,) if isinstance(key, str) else key
                if path[0] in (keys.SUCCESS, keys.SAFETY) and spec[key].dtype == torch.bool:
                    found.append(key)
            self._success_keys = found
        return self._success_keys

    def _honours_render(self) -> bool:
        state_spec = self.parent.full_state_spec
        return state_spec is not None and keys.RENDER in state_spec.keys(True, True)

    # -- input checks ---------------------------------------------------------------------------
    def _read_chunk(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        name = type(self).__name__
        chunk = tensordict.get(self.chunk_key, None)
        exec_len = tensordict.get(self.exec_len_key, None)
        if chunk is None or exec_len is None:
            missing = self.chunk_key if chunk is None else self.exec_len_key
            raise KeyError(
                f"{name} expected {missing!r} before env.step (a horizon strategy such as "
                f"TDHDTransform or FixedHorizon writes it); available keys: "
                f"{list(tensordict.keys(True, True))}."
            )
        batch = tuple(self.parent.batch_size)
        action_shape = tuple(self.parent.full_action_spec[self.action_key].shape[len(batch):])
        expected = (*batch, self.horizon, *action_shape)
        if tuple(chunk.shape) != expected:
            raise ValueError(
                f"{name}: {self.chunk_key!r} must be shaped {expected} ([*B, H, A] with "
                f"H={self.horizon}), got {tuple(chunk.shape)}."
            )
        if exec_len.dtype.is_floating_point or exec_len.dtype == torch.bool:
            raise TypeError(f"{name}: {self.exec_len_key!r} must be an integer tensor, got {exec_len.dtype}.")
        if tuple(exec_len.shape) != batch:
            raise ValueError(
                f"{name}: {self.exec_len_key!r} must be shaped {batch} (one length per env), got "
                f"{tuple(exec_len.shape)}."
            )
        if bool(((exec_len < 1) | (exec_len > self.horizon)).any()):
            raise ValueError(
                f"{name}: {self.exec_len_key!r} must lie in [1, H={self.horizon}], got "
                f"{exec_len.tolist()}."
            )
        executed = torch.arange(self.horizon, device=chunk.device) < exec_len.unsqueeze(-1)
        bad = ~torch.isfinite(chunk).flatten(len(batch) + 1).all(-1) & executed
        if bool(bad.any()):
            where = [tuple(i) for i in bad.nonzero().tolist()]
            raise ValueError(
                f"{name}: non-finite action(s) among the steps to execute at (env..., step) "
                f"{where[:8]}; nothing was sent to the env."
            )
        return chunk, exec_len.to(device=chunk.device, dtype=torch.int64)

    # -- the step loop --------------------------------------------------------------------------
    def _write_step(self, td, chunk, exec_len, index, mask, render):
        td.set(self.action_key, chunk[..., index, :])
        td.set("_step", mask)
        if render:
            td.set(keys.RENDER, exec_len == index + 1)
        return td

    def _record(self, next_td: TensorDictBase, index: int, mask: torch.Tensor, action) -> None:
        st = self._state
        shape = mask.shape
        for key in self.parent.reward_keys:
            reward = next_td.get(key)
            live = mask.reshape(*shape, *([1] * (reward.ndim - mask.ndim)))
            st["reward"][key] = st["reward"][key] + torch.where(live, reward, torch.zeros_like(reward))
            if self.trace:
                st["trace"]["reward"][key][..., index, :] = torch.where(live, reward, 0).reshape(*shape, -1)
        for key in self.success_keys:
            value = next_td.get(key).reshape(*shape, -1)
            st["success"][key] = st["success"][key] | (value & mask.unsqueeze(-1))
            if self.trace:
                st["trace"]["success"][key][..., index, :] = value & mask.unsqueeze(-1)
        st["steps"] = st["steps"] + mask.to(torch.int64)
        if self.trace:
            st["trace"]["action"][..., index, :] = torch.where(
                mask.reshape(*shape, *([1] * (action.ndim - mask.ndim))), action, 0
            ).reshape(*shape, -1)
            st["trace"]["valid"][..., index] = mask

    def _init_state(self, chunk: torch.Tensor) -> None:
        parent = self.parent
        batch = parent.batch_size
        device = chunk.device
        reward = {k: parent.full_reward_spec[k].zero().to(device) for k in parent.reward_keys}
        success = {
            k: torch.zeros(*batch, 1, dtype=torch.bool, device=device) for k in self.success_keys
        }
        state = {"reward": reward, "success": success, "steps": torch.zeros(batch, dtype=torch.int64, device=device)}
        if self.trace:
            H = self.horizon + self.hold_steps
            state["trace"] = {
                "action": torch.zeros(*batch, H, chunk[..., 0, :].reshape(*batch, -1).shape[-1], dtype=chunk.dtype, device=device),
                "valid": torch.zeros(*batch, H, dtype=torch.bool, device=device),
                "reward": {k: torch.zeros(*batch, H, v.reshape(*batch, -1).shape[-1], dtype=v.dtype, device=device) for k, v in reward.items()},
                "success": {k: torch.zeros(*batch, H, 1, dtype=torch.bool, device=device) for k in self.success_keys},
            }
        self._state = state

    def _outputs(self) -> TensorDict:
        """What the outer step reports, as a tensordict of env batch size."""
        st = self._state
        batch = self.parent.batch_size
        out = TensorDict(batch_size=batch, device=st["steps"].device)
        for key, value in st["reward"].items():
            out.set(key, value)
        for key, value in st["success"].items():
            out.set(key, value.reshape(self.parent.full_observation_spec[key].shape))
        out.set(keys.EXEC_STEPS, st["steps"])
        leading = st["steps"].clamp(max=self.hold_steps)  # the steps run while the chunk was computed
        if self.latency == "concurrent":
            carry = self._carry
            out.set(keys.EXEC_HELD, torch.where(carry, 0, leading))
            out.set(keys.EXEC_CARRIED, torch.where(carry, leading, 0))
        else:
            out.set(keys.EXEC_HELD, leading)
        if self.trace:
            tr = st["trace"]
            out.set((*keys.EXEC_TRACE, "action"), tr["action"])
            out.set((*keys.EXEC_TRACE, "valid"), tr["valid"])
            for key, value in tr["reward"].items():
                out.set((*keys.EXEC_TRACE, *_path(key)), value)
            for key, value in tr["success"].items():
                out.set((*keys.EXEC_TRACE, *_path(key)), value)
        return out

    def _done(self, td: TensorDictBase) -> torch.Tensor:
        batch = self.parent.batch_size
        done = torch.zeros(batch, dtype=torch.bool, device=td.device)
        for key in self.parent.done_keys:
            value = td.get(key, None)
            if value is not None:
                done = done | value.reshape(*batch, -1).any(-1)
        return done

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        parent = self.parent
        if not parent.batch_locked:
            raise RuntimeError(
                f"{type(self).__name__} needs a batch-locked env below it (every EnvBase, SerialEnv "
                f"and ParallelEnv is); got {type(parent.base_env).__name__} with batch_locked=False."
            )
        chunk, exec_len = self._read_chunk(tensordict)
        sent = chunk
        if self.latency == "concurrent":
            chunk, exec_len = self._with_carry(chunk, exec_len)
        elif self.hold_steps:
            chunk, exec_len = self._with_hold(chunk, exec_len)
        self._init_state(chunk)
        render = self._honours_render()
        # Envs already done when the chunk arrives execute nothing.
        active = ~self._done(tensordict)
        steps = int(exec_len.max())
        td = tensordict
        for index in range(steps - 1):
            mask = active & (index < exec_len)
            if not bool(mask.any()):
                break
            td = self._write_step(td, chunk, exec_len, index, mask, render)
            td = parent.step(td)
            self._record(td.get("next"), index, mask, chunk[..., index, :])
            td = parent.step_mdp(td)
            active = active & ~(mask & self._done(td))
        index = steps - 1
        mask = active & (index < exec_len)
        td = self._write_step(td, chunk, exec_len, index, mask, render)
        self._final = (index, mask, chunk[..., index, :])
        self._sequence = chunk
        self._sent = sent
        if not bool(mask.any()):
            # TransformedEnv skips the outer step (and this transform's _step) and copies the
            # root entries into "next": put what this chunk reports there.
            td.update(self._outputs())
            self._remember_last_action()
            td.update(self._remaining(td.batch_size, td.device))
        return td

    def _with_carry(self, chunk: torch.Tensor, exec_len: torch.Tensor):
        """``latency="concurrent"``: each env's steps, ``[*B, H + d, A]`` and their number.

        An env with a chunk running executes that chunk's next ``d`` actions (its last one repeated
        past its end), then the new chunk from its action ``d`` on: ``max(exec_len, d)`` steps. An
        env at its episode's first chunk holds the chunk's first action ``d`` steps, then executes
        it from action 0: ``d + exec_len`` steps."""
        batch = self.parent.batch_size
        d, H = self.hold_steps, self.horizon
        if self._prev_chunk is None or self._prev_chunk.shape != chunk.shape:
            self._prev_chunk = torch.zeros_like(chunk)
            self._prev_pos = torch.zeros(batch, dtype=torch.int64, device=chunk.device)
            self._has_last = torch.zeros(batch, dtype=torch.bool, device=chunk.device)
        carry = self._has_last.clone()
        self._carry = carry
        index = (self._prev_pos.unsqueeze(-1) + torch.arange(d, device=chunk.device)).clamp(max=H - 1)
        carried = self._prev_chunk.gather(-2, index.unsqueeze(-1).expand(*index.shape, chunk.shape[-1]))
        pad = chunk[..., -1:, :].expand(*chunk.shape[:-2], d, chunk.shape[-1])  # never executed: keeps H + d
        with_carry = torch.cat([carried, chunk[..., d:, :], pad], dim=-2)
        with_hold = torch.cat([chunk[..., :1, :].expand(*chunk.shape[:-2], d, chunk.shape[-1]), chunk], dim=-2)
        sequence = torch.where(carry.reshape(*batch, 1, 1), with_carry, with_hold)
        return sequence, torch.where(carry, exec_len.clamp(min=d), exec_len + d)

    def _remaining(self, batch, device) -> TensorDict:
        """``latency="concurrent"``: what the arm executes next, per env, if no new chunk took over
        (``("exec", "remaining")``, ``("exec", "remaining_len")``, ``("exec", "next_carry")``)."""
        out = TensorDict(batch_size=batch, device=device)
        if self.latency != "concurrent":
            return out
        H = self.horizon
        action_dim = self.parent.full_action_spec[self.action_key].shape[len(batch):].numel()
        if self._prev_chunk is None:
            out.set(keys.EXEC_REMAINING, torch.zeros(*batch, H, action_dim, device=device))
            out.set(keys.EXEC_REMAINING_LEN, torch.zeros(batch, dtype=torch.int64, device=device))
            out.set(keys.EXEC_NEXT_CARRY, torch.zeros(batch, dtype=torch.int64, device=device))
            return out
        has = self._has_last
        index = (self._prev_pos.unsqueeze(-1) + torch.arange(H, device=self._prev_pos.device)).clamp(max=H - 1)
        remaining = self._prev_chunk.gather(-2, index.unsqueeze(-1).expand(*index.shape, self._prev_chunk.shape[-1]))
        out.set(keys.EXEC_REMAINING, torch.where(has.reshape(*batch, 1, 1), remaining, 0).to(device))
        out.set(keys.EXEC_REMAINING_LEN, torch.where(has, (H - self._prev_pos).clamp(min=0), 0).to(device))
        out.set(keys.EXEC_NEXT_CARRY, torch.where(has, self.hold_steps, 0).to(device=device, dtype=torch.int64))
        return out

    def _with_hold(self, chunk: torch.Tensor, exec_len: torch.Tensor):
        """Prefix each env's chunk with ``hold_steps`` copies of its last command."""
        batch = self.parent.batch_size
        first = chunk[..., 0, :]
        if self._last_action is None or self._last_action.shape != first.shape:
            self._last_action = first.clone()
            self._has_last = torch.zeros(batch, dtype=torch.bool, device=chunk.device)
        hold = torch.where(self._has_last.reshape(*batch, *([1] * (first.ndim - len(batch)))), self._last_action, first)
        held = hold.unsqueeze(-2).expand(*hold.shape[:-1], self.hold_steps, hold.shape[-1])
        return torch.cat([held, chunk], dim=-2), exec_len + self.hold_steps

    def _remember_last_action(self) -> None:
        steps = self._state["steps"]
        if self.latency == "concurrent":
            # the chunk just sent is the one running now; its next action is the one after the
            # last executed (the carried steps stand for its actions 0..d-1, the held ones for none)
            ran = torch.where(self._carry, steps, (steps - self.hold_steps).clamp(min=0))
            started = steps > 0
            self._prev_chunk = torch.where(started.reshape(*steps.shape, 1, 1), self._sent, self._prev_chunk)
            self._prev_pos = torch.where(started, ran, self._prev_pos)
            self._has_last = self._has_last | started
            return
        if not self.hold_steps:
            return
        index = (steps - 1).clamp(min=0)
        seq = self._sequence
        gathered = seq.gather(-2, index.reshape(*index.shape, 1, 1).expand(*index.shape, 1, seq.shape[-1])).squeeze(-2)
        self._last_action = torch.where((steps > 0).reshape(*steps.shape, 1), gathered, self._last_action)
        self._has_last = self._has_last | (steps > 0)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        index, mask, action = self._final
        next_tensordict.pop(keys.RENDER, None)
        self._record(next_tensordict, index, mask, action)
        next_tensordict.update(self._outputs())
        self._remember_last_action()
        next_tensordict.update(self._remaining(next_tensordict.batch_size, next_tensordict.device))
        self._state = self._final = self._sequence = self._sent = self._carry = None
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tensordict_reset.pop(keys.RENDER, None)
        if self._has_last is not None:  # a new episode has no last command to hold
            reset = None if tensordict is None else tensordict.get("_reset", None)
            self._has_last = (
                torch.zeros_like(self._has_last) if reset is None else self._has_last & ~reset.reshape(self._has_last.shape)
            )
        # No chunk has run yet: report zeros, so reset and step outputs share their keys.
        empty = Composite(shape=tensordict_reset.batch_size, device=tensordict_reset.device)
        tensordict_reset.update(self.transform_observation_spec(empty).zero())
        # what runs next: nothing for the envs reset, the running chunk for the others
        return tensordict_reset.update(self._remaining(tensordict_reset.batch_size, tensordict_reset.device))

    # -- specs ------------------------------------------------------------------------------------
    def transform_input_spec(self, input_spec: Composite) -> Composite:
        action_spec = input_spec["full_action_spec"]
        if self.action_key not in action_spec.keys(True, True):
            raise KeyError(f"{type(self).__name__}: the env has no action {self.action_key!r}.")
        leaf = action_spec[self.action_key]
        ndim = input_spec.ndim
        chunk_spec = leaf.clone().unsqueeze(ndim)
        shape = list(chunk_spec.shape)
        shape[ndim] = self.horizon
        del action_spec[self.action_key]
        action_spec[self.chunk_key] = chunk_spec.expand(shape)
        action_spec[self.exec_len_key] = Bounded(
            1, self.horizon, shape=input_spec.shape, dtype=torch.int64, device=leaf.device
        )
        input_spec["full_action_spec"] = action_spec
        # The render flag is this transform's business: the env on top does not expose it.
        state_spec = input_spec["full_state_spec"]
        if state_spec is not None and keys.RENDER in state_spec.keys(True, True):
            del state_spec[keys.RENDER]
            input_spec["full_state_spec"] = state_spec
        return input_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if keys.RENDER in observation_spec.keys(True, True):
            del observation_spec[keys.RENDER]
        batch = observation_spec.shape
        device = observation_spec.device
        total = self.horizon + self.hold_steps
        observation_spec[keys.EXEC_STEPS] = Bounded(0, total, shape=batch, dtype=torch.int64, device=device)
        observation_spec[keys.EXEC_HELD] = Bounded(0, self.hold_steps, shape=batch, dtype=torch.int64, device=device)
        if self.latency == "concurrent":
            adim = self.parent.full_action_spec[self.action_key].shape[len(batch):].numel()
            observation_spec[keys.EXEC_CARRIED] = Bounded(0, self.hold_steps, shape=batch, dtype=torch.int64, device=device)
            observation_spec[keys.EXEC_REMAINING] = Unbounded(
                shape=(*batch, self.horizon, adim), dtype=self.parent.full_action_spec[self.action_key].dtype, device=device)
            observation_spec[keys.EXEC_REMAINING_LEN] = Bounded(0, self.horizon, shape=batch, dtype=torch.int64, device=device)
            observation_spec[keys.EXEC_NEXT_CARRY] = Bounded(0, self.hold_steps, shape=batch, dtype=torch.int64, device=device)
        if self.trace:
            parent = self.parent
            H = self.horizon + self.hold_steps
            action = parent.full_action_spec[self.action_key]
            adim = action.shape[len(batch):].numel()
            observation_spec[(*keys.EXEC_TRACE, "action")] = Unbounded(shape=(*batch, H, adim), dtype=action.dtype, device=device)
            observation_spec[(*keys.EXEC_TRACE, "valid")] = Categorical(2, shape=(*batch, H), dtype=torch.bool, device=device)
            for key in parent.reward_keys:
                spec = parent.full_reward_spec[key]
                rdim = spec.shape[len(batch):].numel()
                observation_spec[(*keys.EXEC_TRACE, *_path(key))] = Unbounded(shape=(*batch, H, rdim), dtype=spec.dtype, device=device)
            for key in self.success_keys:
                observation_spec[(*keys.EXEC_TRACE, *_path(key))] = Categorical(2, shape=(*batch, H, 1), dtype=torch.bool, device=device)
        return observation_spec


def _path(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
