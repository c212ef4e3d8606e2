"""The action expert: velocity v_theta(x_tau, tau, c) of the H action tokens."""
from __future__ import annotations

import torch
from torch import nn

from tdhd_rl.modules.config import PolicyConfig
from tdhd_rl.modules.layers import ExpertLayer, RMSNorm, time_embedding

__all__ = ["ActionExpert"]


class ActionExpert(nn.Module):
    """A smaller transformer over the H action tokens that attends to the prefix KV cache.

    - ``pi0`` (Black et al. 2024; openpi ``pi0.py``): the suffix is ``[state, a_0 .. a_H-1]``;
      the flow time enters through an MLP over the concatenated action and time embeddings.
    - ``pi05`` (Physical Intelligence 2025): the state is in the prefix (discretized); the suffix
      is the action tokens alone and the time enters every layer through adaptive RMSNorm.

    ``forward(x, tau, kv, prefix_mask, state)`` with ``x`` ``[B, K, H, A]`` (normalized actions
    at flow time ``tau`` ``[B, K]``) returns the velocity ``[B, K, H, A]``.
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

    def forward(self, x, tau, kv, prefix_mask, state=None):
        cfg = self.config
        temb = time_embedding(tau, cfg.expert_width)  # [B, K, w]
        tokens = self.action_in(x) + self.pos
        cond = None
        if cfg.variant == "pi0":
            t = temb.unsqueeze(-2).expand(*tokens.shape[:-1], temb.shape[-1])
            tokens = self.time_mlp(torch.cat([tokens, t], dim=-1))
            s = self.state_in(state).unsqueeze(1).unsqueeze(2).expand(-1, x.shape[1], 1, -1)
            tokens = torch.cat([s, tokens], dim=-2)
        else:
            cond = self.time_mlp(temb)
        for layer, layer_kv in zip(self.layers, kv.unbind(1)):
            tokens = layer(tokens, layer_kv[:, 0], layer_kv[:, 1], prefix_mask, cond)
        tokens = tokens[..., -cfg.horizon:, :]
        return self.action_out(self.norm(tokens))
