"""Transformer pieces shared by the prefix encoder and the action expert."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["AdaRMSNorm", "EncoderLayer", "ExpertLayer", "PrefixKV", "RMSNorm", "time_embedding"]


def time_embedding(tau: torch.Tensor, dim: int, max_period: float = 4.0) -> torch.Tensor:
    """Sinusoidal embedding of the flow time ``tau`` in [0, 1] (openpi's ``posemb_sincos``)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period / 4e-3) * torch.arange(half, device=tau.device, dtype=torch.float32) / half)
    angles = tau.float().unsqueeze(-1) * freqs * (2 * math.pi / 4e-3)
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class RMSNorm(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor, modulation=None) -> torch.Tensor:
        """``modulation`` is ignored: the same call as :class:`AdaRMSNorm`'s."""
        return F.rms_norm(x, self.weight.shape, self.weight, 1e-6)


class AdaRMSNorm(nn.Module):
    """RMSNorm whose scale and shift come from a conditioning vector (pi0.5's flow-time path)."""

    def __init__(self, dim: int, cond_dim: int):
        super().__init__()
        self.to_scale_shift = nn.Linear(cond_dim, 2 * dim)
        # near-identity at init (small, not zero, so the time path gets gradients from step 1)
        nn.init.normal_(self.to_scale_shift.weight, std=0.02)
        nn.init.zeros_(self.to_scale_shift.bias)

    def modulation(self, cond: torch.Tensor) -> torch.Tensor:
        """``[..., cond_dim]`` -> ``[..., 2, dim]``: ``1 + scale`` and ``shift``. It does not
        depend on the normalized input, so it can be computed once for many inputs."""
        scale, shift = self.to_scale_shift(cond).unflatten(-1, (2, -1)).unbind(-2)
        return torch.stack([1 + scale, shift], dim=-2)

    def forward(self, x: torch.Tensor, modulation) -> torch.Tensor:
        """``modulation``: ``(1 + scale, shift)`` from :meth:`modulation`, each broadcastable to ``x``."""
        scale, shift = modulation
        return torch.addcmul(shift, F.rms_norm(x, x.shape[-1:], None, 1e-6), scale)


def _split_heads(x: torch.Tensor, heads: int) -> torch.Tensor:
    return x.unflatten(-1, (heads, -1)).transpose(-2, -3)  # [..., T, H*d] -> [..., H, T, d]


def _merge_heads(x: torch.Tensor) -> torch.Tensor:
    return x.transpose(-2, -3).flatten(-2)


class PrefixKV(nn.Module):
    """Keys and values of a prefix layer, from the layer's input (what the expert attends to)."""

    def __init__(self, width: int, heads: int, head_dim: int):
        super().__init__()
        self.heads = heads
        self.norm = RMSNorm(width)
        self.kv = nn.Linear(width, 2 * heads * head_dim, bias=False)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        k, v = self.kv(self.norm(x)).chunk(2, dim=-1)
        return _split_heads(k, self.heads), _split_heads(v, self.heads)


class EncoderLayer(PrefixKV):
    """Pre-norm bidirectional transformer layer over the prefix; also returns its keys/values."""

    def __init__(self, width: int, heads: int, head_dim: int, mlp_ratio: int):
        super().__init__(width, heads, head_dim)
        self.q = nn.Linear(width, heads * head_dim, bias=False)
        self.out = nn.Linear(heads * head_dim, width, bias=False)
        self.norm2 = RMSNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, mlp_ratio * width), nn.GELU(), nn.Linear(mlp_ratio * width, width))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = self.norm(x)
        k, v = (_split_heads(t, self.heads) for t in self.kv(h).chunk(2, dim=-1))
        q = _split_heads(self.q(h), self.heads)
        attn = F.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :])
        x = x + self.out(_merge_heads(attn))
        x = x + self.mlp(self.norm2(x))
        return x, k, v


class ExpertLayer(nn.Module):
    """Action-expert layer: suffix queries attend, in one softmax, to the cached prefix
    keys/values of the encoder layer of the same depth and, bidirectionally, to the suffix itself.

    Tokens are ``[N, T, D]``, one row per trajectory (N = envs x samples). ``prefix_kv``
    ``[2, N, heads, T_p, d]`` is the prefix cache laid out per trajectory (computed once per
    chunk, read by every Euler step); the suffix keys/values of each step are appended to it
    for the attention. ``bias`` ``[N x heads, 1, T_p + T]`` is the additive attention mask (0 or
    -inf). ``modulation`` is the four flow-time vectors of the two adaptive norms
    (:meth:`modulation`), or None with plain RMSNorms (pi0).
    """

    def __init__(self, width: int, heads: int, head_dim: int, mlp_ratio: int, cond_dim: int | None):
        super().__init__()
        self.heads, self.scale = heads, head_dim ** -0.5
        norm = (lambda: AdaRMSNorm(width, cond_dim)) if cond_dim else (lambda: RMSNorm(width))
        self.norm1, self.norm2 = norm(), norm()
        self.qkv = nn.Linear(width, 3 * heads * head_dim, bias=False)
        self.out = nn.Linear(heads * head_dim, width, bias=False)
        self.mlp = nn.Sequential(nn.Linear(width, mlp_ratio * width), nn.GELU(), nn.Linear(mlp_ratio * width, width))

    def modulation(self, cond: torch.Tensor) -> torch.Tensor:
        """``[..., cond_dim]`` -> ``[..., 4, width]``: (1 + scale, shift) of ``norm1``, then of ``norm2``."""
        return torch.cat([self.norm1.modulation(cond), self.norm2.modulation(cond)], dim=-2)

    def forward(self, y, prefix_kv, bias, modulation=None):
        n, t, _ = y.shape
        mod1, mod2 = (None, None) if modulation is None else (modulation[:2], modulation[2:])
        qkv = self.qkv(self.norm1(y, mod1)).view(n, t, 3, self.heads, -1).permute(2, 0, 3, 1, 4)  # [3, N, heads, T, d]
        kv = torch.cat([prefix_kv, qkv[1:]], dim=-2).flatten(1, 2)  # [2, N * heads, T_p + T, d]
        q = qkv[0].reshape(n * self.heads, t, -1)
        # explicit attention: on a CPU at these sizes (d = 16, tens of tokens) it is faster than
        # scaled_dot_product_attention's fused kernel
        scores = torch.baddbmm(bias, q, kv[0].transpose(-1, -2), alpha=self.scale)
        attn = torch.bmm(torch.softmax(scores, dim=-1), kv[1]).view(n, self.heads, t, -1)
        y = y + self.out(attn.transpose(1, 2).reshape(n, t, -1))
        return y + self.mlp(self.norm2(y, mod2))
