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

The stem and the head can also be pretrained on labelled frames alone (``python -m
tdhd_rl.pretrain``, many more object placements than the demonstrations hold): :func:`save_stem`
writes them with the config fields they depend on, :func:`load_stem` puts them into a policy's
prefix encoder (``python -m tdhd_rl.train init_stem=<stem.pt>``).
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from tdhd_rl.modules.normalization import Normalizer

__all__ = ["STEM_FIELDS", "LocalizationHead", "load_stem", "localization_errors", "localization_loss", "save_stem"]

#: the policy config fields a pretrained stem and head depend on (their shapes and inputs)
STEM_FIELDS = ("stem_channels", "stem_strides", "width", "tokens_per_view", "keypoints_per_view", "cameras", "image_size", "state_dim",
               "localization_dim", "localization_hidden")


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


def save_stem(path, stem: nn.Module, head: LocalizationHead, config, **extra) -> None:
    """Write a pretrained conv stem and localization head (its label statistics included) with
    the ``config`` (a :class:`~tdhd_rl.modules.config.PolicyConfig`) fields they depend on."""
    from tdhd_rl._io import atomic_path

    fields = config.to_dict()
    blob = {"stem": stem.state_dict(), "localization_head": head.state_dict(),
            "config": {k: fields[k] for k in STEM_FIELDS}, **extra}
    with atomic_path(path, suffix=".tmp") as tmp:
        torch.save(blob, tmp)


def load_stem(encoder: nn.Module, path) -> dict:
    """Load the stem and head written by :func:`save_stem` into ``encoder`` (a policy's
    :class:`~tdhd_rl.modules.prefix_encoder.PrefixEncoder` with a localization head); the head's
    label statistics become the file's. Returns the file's extra entries (``step``,
    ``metrics``, ...). A file made for another config is an error naming the fields that differ."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"init_stem={path} does not exist (a stem.pt written by python -m tdhd_rl.pretrain).")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or not {"stem", "localization_head", "config"} <= set(blob):
        raise ValueError(f"init_stem={path} is not a stem file of python -m tdhd_rl.pretrain (it has {sorted(blob)[:6]}).")
    if getattr(encoder, "localization_head", None) is None:
        raise ValueError(f"init_stem={path} holds a stem and a localization head; the policy has no localization head "
                         f"(localization_weight = 0): use a policy group with one (policy=pi0_localize).")
    mine = encoder.config.to_dict()
    # a file that predates stem_strides had every conv at stride 2
    theirs = {"stem_strides": [2] * len(blob["config"]["stem_channels"]), **blob["config"]}
    differ = {k: (mine[k], v) for k, v in theirs.items() if _plain(mine[k]) != _plain(v)}
    if differ:
        raise ValueError(f"init_stem={path} was pretrained for another policy config; (this run, the stem file): {differ}. "
                         f"Pretrain with the same policy group and overrides.")
    encoder.stem.load_state_dict(blob["stem"])
    encoder.localization_head.load_state_dict(blob["localization_head"])
    return {k: v for k, v in blob.items() if k not in ("stem", "localization_head", "config")}


def _plain(value):
    return list(value) if isinstance(value, (list, tuple)) else value
