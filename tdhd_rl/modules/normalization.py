"""Action and proprioception normalization from dataset statistics."""
from __future__ import annotations

import torch
from torch import nn

__all__ = ["Normalizer", "compute_stats"]

_EPS = 1e-6


def compute_stats(data: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-dimension mean, std and 1% / 99% quantiles of ``data`` ``[..., D]``."""
    flat = data.detach().reshape(-1, data.shape[-1]).float()
    if flat.shape[0] == 0:
        raise ValueError("cannot compute normalization statistics of an empty tensor.")
    return {
        "mean": flat.mean(0),
        "std": flat.std(0, unbiased=False),
        "q01": torch.quantile(flat, 0.01, dim=0),
        "q99": torch.quantile(flat, 0.99, dim=0),
    }


class Normalizer(nn.Module):
    """z-score (``(x - mean) / std``, pi0) or quantile (``(x - q01) / (q99 - q01) * 2 - 1``,
    pi05, openpi ``transforms.py``) normalization, with the statistics as buffers."""

    def __init__(self, dim: int, mode: str = "quantile", stats: dict[str, torch.Tensor] | None = None):
        super().__init__()
        if mode not in ("zscore", "quantile"):
            raise ValueError(f"normalization mode must be 'zscore' or 'quantile', got {mode!r}.")
        self.mode = mode
        stats = stats or {"mean": torch.zeros(dim), "std": torch.ones(dim), "q01": -torch.ones(dim), "q99": torch.ones(dim)}
        for name in ("mean", "std", "q01", "q99"):
            value = torch.as_tensor(stats[name], dtype=torch.float32)
            if value.shape != (dim,):
                raise ValueError(f"normalization stat {name!r} must have shape ({dim},), got {tuple(value.shape)}.")
            self.register_buffer(name, value.clone())

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        if self.mode == "zscore":
            return (x - self.mean) / (self.std + _EPS)
        return (x - self.q01) / (self.q99 - self.q01 + _EPS) * 2.0 - 1.0

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        if self.mode == "zscore":
            return x * (self.std + _EPS) + self.mean
        return (x + 1.0) / 2.0 * (self.q99 - self.q01 + _EPS) + self.q01

    def stats(self) -> dict[str, torch.Tensor]:
        return {name: getattr(self, name).clone() for name in ("mean", "std", "q01", "q99")}
