"""The action expert: velocity v_theta(x_tau, tau, c) of the H action tokens."""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from tdhd_rl.modules.compiled import CompilableHead
from tdhd_rl.modules.config import PolicyConfig
from tdhd_rl.modules.layers import ExpertLayer, RMSNorm, time_embedding

__all__ = ["ActionExpert", "ExpertContext"]


class ExpertContext(NamedTuple):
    """What the velocity reads from the prefix, laid out once per chunk for N = B x K trajectories
    (:meth:`ActionExpert.context`)."""

    prefix_kv: tuple[torch.Tensor, ...]  #: per layer, the prefix keys and values ``[2, N, heads, T_p, d]``
    bias: torch.Tensor  #: additive attention mask ``[N x heads, 1, T_p + T]``: -inf at padded prefix tokens, else 0
    state_token: torch.Tensor | None  #: pi0: the embedded state ``[N, 1, w]`` (the suffix's first token); pi05: None


class ActionExpert(CompilableHead, nn.Module):
    """A smaller transformer over the H action tokens that attends to the prefix KV cache.

    - ``pi0`` (Black et al. 2024; openpi ``pi0.py``): the suffix is ``[state, a_0 .. a_H-1]``;
      the flow time enters through an MLP over the concatenated action and time embeddings.
    - ``pi05`` (Physical Intelligence 2025): the state is in the prefix (discretized); the suffix
      is the action tokens alone and the time enters every layer through adaptive RMSNorm.

    ``forward(x, tau, kv, prefix_mask, state)`` with ``x`` ``[B, K, H, A]`` (normalized actions
    at flow time ``tau`` ``[B, K]``) returns the velocity ``[B, K, H, A]``. It is the composition
    of three parts that the sampler calls separately, so that an Euler loop does per step only
    the work that depends on ``x``: :meth:`time_conditioning` (depends on ``tau`` alone: computed
    for all steps of the fixed schedule at once), :meth:`context` (depends on the prefix alone:
    once per chunk) and :meth:`velocity`.

    The output head predicts what ``config.prediction`` names (:meth:`head`): the velocity
    itself, or (``"sample"``) the clean chunk ``A_hat``, from which :meth:`velocity` forms
    ``(x - A_hat) / tau``, the velocity of the straight path through ``x`` that ends at ``A_hat``.
    """

    def __init__(self, config: PolicyConfig):
        super().__init__()
        cfg = self.config = config
        w = cfg.expert_width
        self.action_in = nn.Linear(cfg.action_dim, w)
        self.pos = nn.Parameter(torch.randn(cfg.horizon, w) * 0.02)
        if cfg.variant == "pi0":
            self.state_in = nn.Linear(cfg.state_dim, w)
            self.time_mlp = nn.Sequential(nn.Linear(2 * w, w), nn.SiLU(), nn.Linear(w, w))
            cond_dim = None
        else:
            self.time_mlp = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w), nn.SiLU())
            cond_dim = w
        self.layers = nn.ModuleList(
            ExpertLayer(w, cfg.heads, cfg.head_dim, cfg.expert_mlp_ratio, cond_dim) for _ in range(cfg.depth)
        )
        self.norm = RMSNorm(w)
        self.action_out = nn.Linear(w, cfg.action_dim)

    def forward(self, x, tau, kv, prefix_mask, state=None, *, head: bool = False):
        """The velocity ``[B, K, H, A]`` at ``x`` and ``tau`` (``head=True``: the output head's
        prediction instead, what the loss compares: the velocity or the clean chunk, per
        ``config.prediction``)."""
        batch, samples = x.shape[:2]
        tau = tau.expand(batch, samples).reshape(-1)
        cond = self.time_conditioning(tau)
        context = self.context(kv, prefix_mask, state, samples)
        x = x.flatten(0, 1)
        out = self.head(x, cond, context) if head else self.velocity(x, cond, context, tau)
        return out.unflatten(0, (batch, samples))

    def time_conditioning(self, tau: torch.Tensor) -> torch.Tensor:
        """``[*T]`` flow times -> ``[*T, n, 1, w]``, everything of the velocity that depends on
        the time alone. pi05 (n = 4 x depth): each layer's (1 + scale, shift) of its two adaptive
        norms. pi0 (n = 1): the time embedding's part of the action-time MLP's first layer (its
        weight split at the concatenation: action columns, then time columns)."""
        w = self.config.expert_width
        temb = time_embedding(tau, w)
        if self.config.variant == "pi0":
            first = self.time_mlp[0]
            return nn.functional.linear(temb, first.weight[:, w:], first.bias)[..., None, None, :]
        cond = self.time_mlp(temb)
        return torch.cat([layer.modulation(cond) for layer in self.layers], dim=-2).unsqueeze(-2)

    def context(self, kv, prefix_mask, state, num_samples: int) -> ExpertContext:
        """The prefix cache ``[B, L, 2, heads, T_p, d]``, its mask ``[B, T_p]`` and (pi0) the
        normalized state ``[B, state_dim]``, laid out for ``B x num_samples`` trajectories."""
        cfg = self.config
        batch, n = kv.shape[0], kv.shape[0] * num_samples
        per_layer = kv.permute(1, 2, 0, 3, 4, 5).unsqueeze(3)  # [L, 2, B, 1, heads, T_p, d]
        prefix_kv = per_layer.expand(-1, -1, -1, num_samples, -1, -1, -1).reshape(*kv.shape[1:3], n, *kv.shape[3:])
        suffix_len = cfg.horizon + (cfg.variant == "pi0")
        bias = torch.zeros(batch, kv.shape[-2] + suffix_len, device=kv.device, dtype=kv.dtype)
        bias[:, : kv.shape[-2]].masked_fill_(~prefix_mask, float("-inf"))
        bias = bias[:, None, None].expand(batch, num_samples, cfg.heads, -1).reshape(n * cfg.heads, 1, -1)
        state_token = None
        if cfg.variant == "pi0":
            state_token = self.state_in(state)[:, None, None].expand(-1, num_samples, -1, -1).reshape(n, 1, -1)
        return ExpertContext(prefix_kv.unbind(0), bias, state_token)

    def velocity(self, x, cond, context: ExpertContext, tau) -> torch.Tensor:
        """``x`` ``[N, H, A]`` (N = B x K, trajectory-major as :meth:`context` lays them out),
        ``cond`` from :meth:`time_conditioning` (``[N, n, 1, w]``, or ``[n, 1, w]`` for a time
        shared by all) at flow time ``tau`` (a scalar or ``[N]``, > 0) -> the velocity ``[N, H, A]``."""
        out = self.head(x, cond, context)
        if self.config.prediction == "velocity":
            return out
        tau = torch.as_tensor(tau, dtype=x.dtype, device=x.device)
        return (x - out) / (tau.reshape(-1, 1, 1) if tau.dim() else tau)

    def eager_head(self, x, cond, context: ExpertContext) -> torch.Tensor:
        """The output head's prediction ``[N, H, A]`` (arguments as :meth:`velocity`): the
        velocity, or the clean chunk with ``config.prediction = "sample"``. :meth:`head` runs it,
        through ``torch.compile`` after ``set_compiled(True)`` (:mod:`~tdhd_rl.modules.compiled`)."""
        cfg = self.config
        mods = cond.unbind(-3)
        tokens = self.action_in(x) + self.pos
        if cfg.variant == "pi0":
            first = self.time_mlp[0]
            tokens = nn.functional.linear(tokens, first.weight[:, : cfg.expert_width]) + mods[0]
            tokens = self.time_mlp[2](self.time_mlp[1](tokens))
            tokens = torch.cat([context.state_token, tokens], dim=-2)
            layer_mods = [None] * cfg.depth
        else:
            layer_mods = [mods[4 * i: 4 * i + 4] for i in range(cfg.depth)]
        for layer, prefix_kv, modulation in zip(self.layers, context.prefix_kv, layer_mods):
            tokens = layer(tokens, prefix_kv, context.bias, modulation)
        return self.action_out(self.norm(tokens[:, -cfg.horizon:]))
