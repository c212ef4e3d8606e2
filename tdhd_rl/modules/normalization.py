"""Action and proprioception normalization from dataset statistics."""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["FRAME_REFERENCES", "ActionFrame", "Normalizer", "compute_stats", "instruction_groups", "stats_group"]

_EPS = 1e-6


def compute_stats(data: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-dimension mean, std and 1% / 99% quantiles of ``data`` ``[..., D]``.

    A dim whose spread lies in its tails, not between its quantiles (``q99 - q01 < 2 std``, e.g.
    one stage's idle wrist rotation, constant to 0.4 mrad in 98% of its chunk steps and 0.4 rad
    off in the steps that cross into the next stage), takes its minimum and maximum instead: with
    its quantile range its few other values would normalize to +-2000 (a Gaussian's 1-99% range
    is 4.65 std, so ordinary dims keep their quantiles)."""
    flat = data.detach().reshape(-1, data.shape[-1]).float()
    if flat.shape[0] == 0:
        raise ValueError("cannot compute normalization statistics of an empty tensor.")
    q01, q99 = torch.quantile(flat, 0.01, dim=0), torch.quantile(flat, 0.99, dim=0)
    std = flat.std(0, unbiased=False)
    degenerate = (q99 - q01) < 2.0 * std
    return {
        "mean": flat.mean(0),
        "std": std,
        "q01": torch.where(degenerate, flat.min(0).values, q01),
        "q99": torch.where(degenerate, flat.max(0).values, q99),
    }


class Normalizer(nn.Module):
    """z-score (``(x - mean) / std``, pi0) or quantile (``(x - q01) / (q99 - q01) * 2 - 1``,
    pi05, openpi ``transforms.py``) normalization, with the statistics as buffers.

    ``groups=G > 0`` holds one set of statistics per group (``[G, dim]``, e.g. per stage) and
    every call takes ``group``, the group index of each leading batch element (``[*B]``, the
    leading dims of ``x``)."""

    def __init__(self, dim: int, mode: str = "quantile", stats: dict[str, torch.Tensor] | None = None, *, groups: int = 0):
        super().__init__()
        if mode not in ("zscore", "quantile"):
            raise ValueError(f"normalization mode must be 'zscore' or 'quantile', got {mode!r}.")
        if isinstance(groups, bool) or not isinstance(groups, int) or groups < 0:
            raise ValueError(f"normalizer groups must be a non-negative integer, got {groups!r}.")
        self.mode, self.groups = mode, groups
        shape = (dim,) if groups == 0 else (groups, dim)
        identity = {"mean": 0.0, "std": 1.0, "q01": -1.0, "q99": 1.0}
        for name in ("mean", "std", "q01", "q99"):
            value = torch.full(shape, identity[name]) if stats is None else torch.as_tensor(stats[name], dtype=torch.float32)
            if value.shape != shape:
                raise ValueError(f"normalization stat {name!r} must have shape {shape}, got {tuple(value.shape)}.")
            self.register_buffer(name, value.clone())

    def _stat(self, name: str, x: torch.Tensor, group) -> torch.Tensor:
        value = getattr(self, name)
        if self.groups == 0:
            return value
        if group is None:
            raise ValueError(f"this normalizer holds {self.groups} sets of statistics (one per stage): pass group=, "
                             "the set of each batch element.")
        group = torch.as_tensor(group, device=value.device).long()
        bad = group[(group < 0) | (group >= self.groups)]
        if bad.numel():
            raise IndexError(f"normalizer group {bad.unique().tolist()} outside [0, {self.groups}).")
        extra = x.dim() - group.dim() - 1
        if extra < 0 or tuple(x.shape[:group.dim()]) != tuple(group.shape):
            raise ValueError(f"group of shape {tuple(group.shape)} does not lead x of shape {tuple(x.shape)}.")
        return value[group].reshape(*group.shape, *([1] * extra), value.shape[-1])

    def normalize(self, x: torch.Tensor, group=None) -> torch.Tensor:
        if self.mode == "zscore":
            return (x - self._stat("mean", x, group)) / (self._stat("std", x, group) + _EPS)
        q01 = self._stat("q01", x, group)
        return (x - q01) / (self._stat("q99", x, group) - q01 + _EPS) * 2.0 - 1.0

    def unnormalize(self, x: torch.Tensor, group=None) -> torch.Tensor:
        if self.mode == "zscore":
            return x * (self._stat("std", x, group) + _EPS) + self._stat("mean", x, group)
        q01 = self._stat("q01", x, group)
        return (x + 1.0) / 2.0 * (self._stat("q99", x, group) - q01 + _EPS) + q01

    def stats(self) -> dict[str, torch.Tensor]:
        return {name: getattr(self, name).clone() for name in ("mean", "std", "q01", "q99")}

    def jitter(self, x: torch.Tensor, scale: float, generator: torch.Generator | None = None) -> torch.Tensor:
        """``x`` plus Gaussian noise of ``scale`` times each dim's std (an augmentation in the
        data's own units, e.g. the proprioception noise of training), drawn on the CPU from
        ``generator`` so a seeded run draws the same noise on any device."""
        if self.groups:
            raise ValueError("jitter needs a normalizer with one set of statistics (groups = 0).")
        if not scale:
            return x
        noise = torch.randn(x.shape, generator=generator).to(x)
        return x + float(scale) * self.std.to(x) * noise


def instruction_groups(texts: list[str], instructions: tuple[str, ...] | list[str], *, where: str = "") -> torch.Tensor:
    """The index in ``instructions`` of each of ``texts`` (the statistics row of its stage)."""
    index = {text: i for i, text in enumerate(instructions)}
    unknown = sorted({t for t in texts if t not in index})
    if unknown:
        raise KeyError(f"{where or 'the policy'}: instruction(s) {unknown} have no action statistics; the policy's "
                       f"per-stage statistics cover {list(instructions)}.")
    return torch.tensor([index[t] for t in texts], dtype=torch.long)


def stats_group(tensordict, instructions, *, where: str = ""):
    """The per-stage statistics row of every element of ``tensordict`` (its instruction's index
    in ``instructions``, shaped like its batch), or None with no per-stage statistics."""
    if not instructions:
        return None
    from tdhd_rl.modules.prefix_encoder import instruction_texts

    texts = instruction_texts(tensordict)
    group = instruction_groups(texts, instructions, where=where)
    shape = tuple(tensordict.batch_size)
    if group.numel() != max(1, int(torch.Size(shape).numel())):
        raise ValueError(f"{where or 'the policy'}: {group.numel()} instructions for a batch of shape {shape}.")
    return group.reshape(shape)


#: what the relative dims of an :class:`ActionFrame` are relative to
FRAME_REFERENCES = ("state", "object", "estimate")


class ActionFrame(nn.Module):
    """Which action dims are predicted relative to a reference (openpi's ``DeltaActions`` /
    ``AbsoluteActions`` pair): ``to_delta`` subtracts ``reference[..., reference_dims]`` from
    ``chunk[..., action_dims]`` at every chunk step, ``to_absolute`` adds it back. With no dims
    both are the identity (absolute actions).

    ``reference="state"``: relative to the measured proprioception (``("observation", "state")``).
    In this project's layout the TCP positions (action dims 0-2 / 7-9, state dims 12-14 / 18-20):
    the chunk becomes "where to move from here", which the wrist views see directly, while the
    rotation vectors (not additive) and the jaws stay absolute.

    ``reference="object"``: relative to the tracked object state (``("observation", "tracked")``,
    the dims index it): each arm's TCP targets relative to a tracked point (the suite's
    :attr:`~tdhd_rl.envs.tasks.suite.Suite.object_frame`, e.g. the needle midpoint), the frame an
    object-centric policy predicts in: a grasp at the object is the same target wherever the
    object lies.

    ``reference="estimate"``: the object frame with the policy's own estimate of the tracked
    layout in place of the tracker's (``("vla_action", "object_estimate")``, written by an image
    policy's localization head; the ``tracked`` argument carries it): an image policy that aims at
    where it sees the needle, not near where its arm already is.
    """

    def __init__(self, action_dims=(), state_dims=(), reference: str = "state"):
        super().__init__()
        if len(action_dims) != len(state_dims):
            raise ValueError(f"action_dims {list(action_dims)} and state_dims {list(state_dims)} differ in length.")
        if reference not in FRAME_REFERENCES:
            raise ValueError(f"ActionFrame reference must be one of {FRAME_REFERENCES}, got {reference!r}.")
        self.reference = reference
        self.register_buffer("action_dims", torch.as_tensor(list(action_dims), dtype=torch.long), persistent=False)
        self.register_buffer("state_dims", torch.as_tensor(list(state_dims), dtype=torch.long), persistent=False)

    @property
    def is_absolute(self) -> bool:
        return self.action_dims.numel() == 0

    @property
    def reference_key(self):
        """Where the reference is read: ``keys.STATE``, ``keys.TRACKED`` or ``keys.OBJECT_ESTIMATE``."""
        from tdhd_rl import keys

        return {"state": keys.STATE, "object": keys.TRACKED, "estimate": keys.OBJECT_ESTIMATE}[self.reference]

    def _pick(self, state, tracked):
        ref = state if self.reference == "state" else tracked
        if ref is None:
            raise KeyError(f"relative actions (reference {self.reference!r}) need the {self.reference_key} the chunk was "
                           f"predicted from.")
        return ref

    def _offset(self, chunk: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
        lead = chunk.shape[:-2]
        ref = ref.to(chunk.dtype)
        if ref.shape[:-1] != lead:
            # a chunk [*B, K, H, A] predicted from a reference [*B, S]: broadcast over K
            ref = ref.reshape(*ref.shape[:-1], *([1] * (len(lead) - ref.dim() + 1)), ref.shape[-1])
        offset = torch.zeros(*ref.shape[:-1], 1, chunk.shape[-1], dtype=chunk.dtype, device=chunk.device)
        offset[..., 0, self.action_dims] = ref[..., self.state_dims]
        return offset

    def to_delta(self, chunk: torch.Tensor, state: torch.Tensor | None, tracked: torch.Tensor | None = None) -> torch.Tensor:
        """Absolute chunk ``[*B, H, A]`` -> relative to the reference (``state`` ``[*B, S]``, or
        ``tracked`` ``[*B, D]``: the tracked object state or, ``reference="estimate"``, its estimate)."""
        return chunk if self.is_absolute else chunk - self._offset(chunk, self._pick(state, tracked))

    def to_absolute(self, chunk: torch.Tensor, state: torch.Tensor | None, tracked: torch.Tensor | None = None) -> torch.Tensor:
        """Relative chunk ``[*B, (K,) H, A]`` -> absolute targets."""
        return chunk if self.is_absolute else chunk + self._offset(chunk, self._pick(state, tracked))

    def extra_repr(self) -> str:
        if self.is_absolute:
            return "absolute"
        return f"action_dims={self.action_dims.tolist()}, {self.reference}_dims={self.state_dims.tolist()}"
