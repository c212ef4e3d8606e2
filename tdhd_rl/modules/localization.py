"""Localization supervision: where the objects are, read off the views' keypoints (training only).

The simulator knows where the needle's midpoint and tips (the lesion, the tissue's points) are in
every frame; a demonstration records them at ``("labels", "objects")`` (the suite's tracked
layout, noise-free). :class:`LocalizationHead` predicts them from each camera's spatial-softmax
keypoints (the ones the prefix encoder turns into tokens) and the normalized proprioception
(which places a wrist camera, and the instrument an exterior view sees beside the object), one
small MLP per view, in the labels' normalized units. :func:`localization_loss` is its MSE,
added to the flow-matching loss with ``PolicyConfig.localization_weight``
(:class:`~tdhd_rl.modules.policy.FlowMatchingLoss`), so the keypoints are trained to locate the
objects (Levine et al. 2016's pose supervision of a spatial-softmax encoder). The policy's
inputs stay the views, the instruction and the proprioception: inference never calls the head.
"""
from __future__ import annotations

import torch
from torch import nn

from tdhd_rl.modules.normalization import Normalizer

__all__ = ["LocalizationHead", "localization_errors", "localization_loss"]


class LocalizationHead(nn.Module):
    """``keypoints [N, V, K, 2]`` and ``norm_state [N, S]`` -> ``[N, V, D]``: each view's
    estimate of the normalized object labels (``normalizer`` holds the labels' statistics)."""

    def __init__(self, views: int, keypoints: int, state_dim: int, out_dim: int, hidden: int, normalizer: Normalizer):
        super().__init__()
        self.views, self.keypoints, self.out_dim = views, keypoints, out_dim
        self.normalizer = normalizer
        self.mlps = nn.ModuleList(
            nn.Sequential(nn.Linear(2 * keypoints + state_dim, hidden), nn.GELU(), nn.Linear(hidden, hidden), nn.GELU(),
                          nn.Linear(hidden, out_dim))
            for _ in range(views)
        )

    def forward(self, keypoints: torch.Tensor, norm_state: torch.Tensor) -> torch.Tensor:
        if keypoints.shape[1:] != (self.views, self.keypoints, 2):
            raise ValueError(f"LocalizationHead: expected keypoints [N, {self.views}, {self.keypoints}, 2], got {tuple(keypoints.shape)}.")
        return torch.stack(
            [mlp(torch.cat([keypoints[:, v].flatten(1), norm_state], dim=-1)) for v, mlp in enumerate(self.mlps)], dim=1
        )


def localization_loss(head: LocalizationHead, prediction: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """MSE of every view's prediction ``[N, V, D]`` against the labels ``[N, D]`` (metres),
    in the labels' normalized units, averaged over views and dims."""
    target = head.normalizer.normalize(labels.float()).unsqueeze(1)
    return (prediction - target).pow(2).mean()


def localization_errors(head: LocalizationHead, prediction: torch.Tensor, labels: torch.Tensor, layout) -> dict:
    """Each view's error on each entry of the labels' ``layout`` (``((name, size), ...)``, the
    suite's tracked layout): ``{name: [N, V]}``, the Euclidean norm of the estimate's difference
    in the labels' units (metres for a point; a unit vector's or a count's own units)."""
    estimate = head.normalizer.unnormalize(prediction)  # [N, V, D]
    diff = estimate - labels.float().unsqueeze(1)
    out, start = {}, 0
    for name, size in layout:
        out[name] = diff[..., start:start + int(size)].norm(dim=-1)
        start += int(size)
    if start != labels.shape[-1]:
        raise ValueError(f"localization_errors: the layout {list(layout)} covers {start} dims, the labels have {labels.shape[-1]}.")
    return out
