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

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + 1e-6) * self.weight


class AdaRMSNorm(nn.Module):
    """RMSNorm whose scale and shift come from a conditioning vector (pi0.5's flow-time path)."""

    def __init__(self, dim: int, cond_dim: int):
        super().__init__()
        self.to_scale_shift = nn.Linear(cond_dim, 2 * dim)
        # near-identity at init (small, not zero, so the time path gets gradients from step 1)
        nn.init.normal_(self.to_scale_shift.weight, std=0.02)
        nn.init.zeros_(self.to_scale_shift.bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        normed = x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + 1e-6)
        scale, shift = self.to_scale_shift(cond).unsqueeze(-2).chunk(2, dim=-1)
        return normed * (1 + scale) + shift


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
    """Action-expert layer: suffix queries attend to the cached prefix keys/values of the encoder
    layer of the same depth and, bidirectionally, to the suffix itself.

    The suffix carries a sample dim (``[B, K, T, D]``) that the prefix cache (``[B, H, T_p, d]``)
    does not: the K trajectories share the one cache, which is neither copied nor modified
    between Euler steps.
    """

    def __init__(self, width: int, heads: int, head_dim: int, mlp_ratio: int, cond_dim: int | None):
        super().__init__()
        self.heads, self.scale = heads, head_dim ** -0.5
        norm = (lambda: AdaRMSNorm(width, cond_dim)) if cond_dim else (lambda: RMSNorm(width))
        self.norm1, self.norm2 = norm(), norm()
        self.qkv = nn.Linear(width, 3 * heads * head_dim, bias=False)
        self.out = nn.Linear(heads * head_dim, width, bias=False)
        self.mlp = nn.Sequential(nn.Linear(width, mlp_ratio * width), nn.GELU(), nn.Linear(mlp_ratio * width, width))

    def forward(self, y, prefix_k, prefix_v, prefix_mask, cond=None):
        B, K, T, _ = y.shape
        H = self.heads
        q, k, v = (t.unflatten(-1, (H, -1)).permute(0, 3, 1, 2, 4) for t in self.qkv(self.norm1(y, cond)).chunk(3, dim=-1))
        # [B, H, K, T, d]. The K samples' queries are stacked along the token axis against the
        # one prefix cache [B, H, T_p, d]: a plain batched matmul, the cache is never copied.
        n_p = prefix_k.shape[-2]
        scores_p = (q.reshape(B, H, K * T, -1) @ prefix_k.transpose(-1, -2)).view(B, H, K, T, n_p) * self.scale
        scores_p = scores_p.masked_fill(~prefix_mask[:, None, None, None, :], float("-inf"))
        scores_s = (q @ k.transpose(-1, -2)) * self.scale  # each sample attends to its own suffix
        weights = torch.softmax(torch.cat([scores_p, scores_s], dim=-1), dim=-1)
        attn = (weights[..., :n_p].reshape(B, H, K * T, n_p) @ prefix_v).view(B, H, K, T, -1)
        attn = attn + weights[..., n_p:] @ v
        y = y + self.out(attn.permute(0, 2, 3, 1, 4).flatten(-2))
        y = y + self.mlp(self.norm2(y, cond))
        return y
