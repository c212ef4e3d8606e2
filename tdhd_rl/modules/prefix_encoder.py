"""The prefix encoder: camera views and/or tracked state + instruction (+ discretized state for pi05) -> per-layer KV cache."""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from tdhd_rl import keys
from tdhd_rl.language import InstructionTokenizer
from tdhd_rl.modules.config import PolicyConfig
from tdhd_rl.modules.layers import EncoderLayer, PrefixKV
from tdhd_rl.modules.localization import LocalizationHead
from tdhd_rl.modules.normalization import Normalizer

__all__ = ["ConvStem", "SpatialSoftmax", "PrefixEncoder", "TrackedStateTokens", "instruction_texts"]


class SpatialSoftmax(nn.Module):
    """Keypoints of a feature map (Levine et al. 2016; robomimic's ``SpatialSoftmax``): a 1x1
    conv to ``num_kp`` heat maps, a softmax over each map (learned temperature), and the
    expected image coordinates in [-1, 1]. Sub-cell precise where average pooling is not."""

    def __init__(self, channels: int, num_kp: int):
        super().__init__()
        self.heat = nn.Conv2d(channels, num_kp, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``[N, C, h, w]`` -> ``[N, num_kp, 2]`` (x, y)."""
        heat = self.heat(features)
        n, k, h, w = heat.shape
        weights = torch.softmax(heat.flatten(2) / self.log_temperature.exp(), dim=-1).view(n, k, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=heat.device, dtype=heat.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=heat.device, dtype=heat.dtype)
        return torch.stack([(weights.sum(2) * xs).sum(-1), (weights.sum(3) * ys).sum(-1)], dim=-1)


class ConvStem(nn.Module):
    """A small conv stem trained from scratch: stride-2 convs, then pooling to a token grid, and
    (``keypoints > 0``) one token per spatial-softmax keypoint: its coordinates through a linear
    map plus a learned embedding of which keypoint it is."""

    def __init__(self, channels: tuple[int, ...], width: int, tokens: int, keypoints: int = 0, strides: tuple[int, ...] = ()):
        super().__init__()
        strides = tuple(strides) or (2,) * len(channels)
        if len(strides) != len(channels):
            raise ValueError(f"ConvStem: {len(strides)} strides {list(strides)} for {len(channels)} convs {list(channels)}.")
        layers, c_in = [], 3
        for c, stride in zip(channels, strides):
            layers += [nn.Conv2d(c_in, c, 3, stride=stride, padding=1), nn.GroupNorm(min(8, c), c), nn.GELU()]
            c_in = c
        self.body = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(round(tokens ** 0.5))
        self.proj = nn.Linear(c_in, width)
        self.keypoints = SpatialSoftmax(c_in, keypoints) if keypoints else None
        if keypoints:
            self.kp_proj = nn.Linear(2, width)
            self.kp_embed = nn.Parameter(torch.randn(keypoints, width) * 0.02)

    @classmethod
    def from_config(cls, config) -> "ConvStem":
        """The stem of a :class:`~tdhd_rl.modules.config.PolicyConfig`."""
        return cls(config.stem_channels, config.width, config.tokens_per_view, config.keypoints_per_view, config.stem_strides)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """uint8 ``[N, 3, H, W]`` -> ``[N, tokens + keypoints, width]``."""
        return self.encode(image)[0]

    def encode(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The tokens and the spatial-softmax keypoints ``[N, keypoints, 2]`` they embed (None
        without keypoints)."""
        x = self.body(image.float() / 127.5 - 1.0)
        tokens = self.proj(self.pool(x).flatten(2).transpose(1, 2))
        if self.keypoints is None:
            return tokens, None
        points = self.keypoints(x)
        return torch.cat([tokens, self.kp_proj(points) + self.kp_embed], dim=1), points


class TrackedStateTokens(nn.Module):
    """The normalized tracked state ``[N, D]`` as ``ceil(D / group)`` prefix tokens: the vector
    split into consecutive groups of ``group`` dims (the last one zero-padded), each group
    through its own linear map to ``width``; the bias of each map is a learned embedding of
    which group it is. With ``group = 3`` a token is one tracked point (needle midpoint, a tip,
    the lesion point): attention then relates points to one another and to the action tokens.

    ``stale`` (zero at initialization, so a policy never trained on dropouts ignores them) is
    added to every tracked token of a row whose ``("observation", "tracked_valid")`` is False:
    the tracker missed its last refresh and the values are its last report."""

    def __init__(self, dim: int, group: int, width: int):
        super().__init__()
        self.dim, self.group = dim, group
        self.num_tokens = -(-dim // group)
        bound = 1.0 / math.sqrt(group)  # nn.Linear's default initialization, per group
        self.weight = nn.Parameter(torch.empty(self.num_tokens, group, width).uniform_(-bound, bound))
        self.embed = nn.Parameter(torch.randn(self.num_tokens, width) * 0.02)
        self.stale = nn.Parameter(torch.zeros(width))

    def forward(self, tracked: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """``[N, D]`` (and ``[N]`` bool) -> ``[N, num_tokens, width]``."""
        x = nn.functional.pad(tracked, (0, self.num_tokens * self.group - self.dim)).unflatten(-1, (self.num_tokens, self.group))
        tokens = torch.einsum("ngi,giw->ngw", x, self.weight) + self.embed
        if valid is not None:
            tokens = tokens + (~valid).to(tokens.dtype)[:, None, None] * self.stale
        return tokens


def instruction_texts(tensordict: TensorDictBase, key=keys.INSTRUCTION) -> list[str]:
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(f"the policy needs the instruction at {key!r}.")
    data = value.tolist() if hasattr(value, "tolist") else value
    if isinstance(data, str):
        return [data]
    flat = []

    def walk(x):
        if isinstance(x, str):
            flat.append(x)
        else:
            for item in x:
                walk(item)

    walk(data)
    return flat


class PrefixEncoder(TensorDictModuleBase):
    """Tokenize the groups the policy reads (camera views, tracked state: ``config.observation``),
    the instruction and (pi05) the state; run the prefix transformer once; write every layer's
    keys and values (the prefix KV cache) for the action expert.

    Reads ``"language_instruction"``, ``("observation", "state")`` and, by observation mode,
    ``("observation", "image", <camera>)`` uint8 ``[*B, 3, H, W]`` for each configured camera
    (``"image"``) and ``("observation", "tracked")`` ``[*B, D]`` with, if present,
    ``("observation", "tracked_valid")`` ``[*B, 1]`` (``"state"``). Writes ``("policy",
    "prefix_kv")``, ``("policy", "prefix_mask")`` and ``("policy", "state")`` (normalized), and
    with ``delta_reference="estimate"`` the localization head's object estimate at
    ``("vla_action", "object_estimate")`` (:meth:`object_estimate`). The prefix is ``[image
    tokens | estimate token | text tokens | tracked tokens | pi05 state tokens]``, the groups
    the mode lacks left out; without images no conv stem is built. An optional
    ``pretrained_stem`` (an ``nn.Module`` mapping ``[N, 3, H, W]`` uint8 to ``[N, tokens,
    width]``, loaded from local files) replaces the conv stem.
    """

    def __init__(
        self,
        config: PolicyConfig,
        tokenizer: InstructionTokenizer,
        state_normalizer: Normalizer,
        *,
        tracked_normalizer: Normalizer | None = None,
        relative_normalizer: Normalizer | None = None,
        label_normalizer: Normalizer | None = None,
        pretrained_stem: nn.Module | None = None,
    ):
        super().__init__()
        cfg = self.config = config
        self.tokenizer = tokenizer
        self.state_normalizer = state_normalizer
        # ("observation", "tracked_valid") is optional: absent, every report is fresh
        self.in_keys = cfg.observation_keys() + [keys.INSTRUCTION, keys.STATE] + ([keys.TRACKED_VALID] if cfg.reads_state else [])
        self.out_keys = [keys.KV_CACHE, keys.PREFIX_MASK, keys.NORM_STATE]
        # created in the order of the image-only encoder, so that one built from a seed has the
        # weights it had before the observation modes existed
        if cfg.reads_image:
            self.stem = pretrained_stem or ConvStem.from_config(cfg)
            self.image_tokens = cfg.tokens_per_view + cfg.keypoints_per_view  #: per view
            self.view_embed = nn.Parameter(torch.zeros(len(cfg.cameras), self.image_tokens, cfg.width))
        elif pretrained_stem is not None:
            raise ValueError(f"a pretrained_stem encodes camera views, which observation={cfg.observation!r} does not read.")
        else:
            self.stem, self.image_tokens, self.view_embed = None, 0, None
        self.text_embed = nn.Embedding(tokenizer.vocab_size, cfg.width)
        self.text_pos = nn.Parameter(torch.zeros(cfg.max_text_tokens, cfg.width))
        if cfg.variant == "pi05":
            self.state_embed = nn.Embedding(cfg.state_bins, cfg.width)
            self.state_pos = nn.Parameter(torch.zeros(cfg.state_dim, cfg.width))
        for p in (self.view_embed, self.text_pos) + ((self.state_pos,) if cfg.variant == "pi05" else ()):
            if p is not None:
                nn.init.normal_(p, std=0.02)
        # depth - 1 full layers, each giving the keys/values of its input, and a last key/value
        # projection of their output: the expert's layer l attends to the prefix at depth l
        self.layers = nn.ModuleList(
            EncoderLayer(cfg.width, cfg.heads, cfg.head_dim, cfg.mlp_ratio) for _ in range(cfg.depth - 1)
        )
        self.last_kv = PrefixKV(cfg.width, cfg.heads, cfg.head_dim)
        if cfg.reads_state:
            self.tracked_normalizer = Normalizer(cfg.tracked_dim, cfg.normalization) if tracked_normalizer is None else tracked_normalizer
            if self.tracked_normalizer.mean.shape != (cfg.tracked_dim,):
                raise ValueError(f"tracked_normalizer has {self.tracked_normalizer.mean.shape[0]} dims, tracked_dim is {cfg.tracked_dim}.")
            self.tracked_embed = TrackedStateTokens(cfg.tracked_dim, cfg.tracked_group, cfg.width)
        elif tracked_normalizer is not None:
            raise ValueError(f"tracked_normalizer given but observation={cfg.observation!r} does not read the tracked state.")
        else:
            self.tracked_normalizer, self.tracked_embed = None, None
        if cfg.relative_tracked:
            n = len(cfg.relative_state_dims)
            self.relative_normalizer = Normalizer(n, cfg.normalization) if relative_normalizer is None else relative_normalizer
            if self.relative_normalizer.mean.shape != (n,):
                raise ValueError(f"relative_normalizer has {self.relative_normalizer.mean.shape[0]} dims, the relative geometry {n}.")
            self.relative_embed = TrackedStateTokens(n, 3, cfg.width)
        elif relative_normalizer is not None:
            raise ValueError("relative_normalizer given but the config has relative_tracked=False.")
        else:
            self.relative_normalizer, self.relative_embed = None, None
        if cfg.localization:
            if pretrained_stem is not None:
                raise ValueError("localization_weight > 0 trains the conv stem's keypoints; a pretrained_stem has none.")
            label_normalizer = label_normalizer or Normalizer(cfg.localization_dim, cfg.normalization)
            if label_normalizer.mean.shape != (cfg.localization_dim,):
                raise ValueError(f"label_normalizer has {label_normalizer.mean.shape[0]} dims, localization_dim is {cfg.localization_dim}.")
            #: training only (docs/policy.md, "Localization supervision"): FlowMatchingLoss calls it
            self.localization_head = LocalizationHead(len(cfg.cameras), cfg.keypoints_per_view, cfg.state_dim,
                                                      cfg.localization_dim, cfg.localization_hidden, label_normalizer)
        elif label_normalizer is not None:
            raise ValueError("label_normalizer given but the config has no localization head (localization_weight = 0).")
        else:
            self.localization_head = None
        if cfg.estimate_tokens:
            #: the estimated object frame (``delta_reference="estimate"``): the head's estimate,
            #: normalized, as one prefix token
            self.estimate_embed = nn.Linear(cfg.localization_dim, cfg.width)
            self.out_keys.append(keys.OBJECT_ESTIMATE)
        else:
            self.estimate_embed = None

    @property
    def num_prefix_tokens(self) -> int:
        """T_p: image tokens (``"image"`` modes) + ``max_text_tokens`` + tracked tokens
        (``"state"`` modes) + the pi05 state tokens."""
        cfg = self.config
        return (len(cfg.cameras) * self.image_tokens * cfg.reads_image + cfg.estimate_tokens + cfg.max_text_tokens
                + cfg.tracked_tokens + cfg.relative_tokens + (cfg.state_dim if cfg.variant == "pi05" else 0))

    def _images(self, tensordict: TensorDictBase, batch: int) -> tuple[torch.Tensor, torch.Tensor | None]:
        cfg, views = self.config, []
        for cam in cfg.cameras:
            image = tensordict.get(keys.camera_key(cam), None)
            if image is None:
                raise KeyError(f"the policy needs the camera {cam!r} at {keys.camera_key(cam)!r}.")
            image = image.reshape(-1, *image.shape[-3:])
            if tuple(image.shape[-3:]) != (3, *cfg.image_size):
                raise ValueError(
                    f"camera {cam!r}: expected uint8 images [*B, 3, {cfg.image_size[0]}, {cfg.image_size[1]}], "
                    f"got {tuple(image.shape[-3:])}."
                )
            if image.dtype != torch.uint8:
                raise TypeError(f"camera {cam!r}: expected uint8 images, got {image.dtype}.")
            views.append(image)
        images = torch.stack(views, dim=1)  # [N, V, 3, H, W]
        if isinstance(self.stem, ConvStem):
            tokens, points = self.stem.encode(images.flatten(0, 1))
        else:  # a pretrained stem: tokens only
            tokens, points = self.stem(images.flatten(0, 1)), None
        tokens = tokens.unflatten(0, (batch, len(cfg.cameras)))
        points = None if points is None else points.unflatten(0, (batch, len(cfg.cameras)))
        return (tokens + self.view_embed).flatten(1, 2), points

    def _tracked(self, tensordict: TensorDictBase, state: torch.Tensor) -> torch.Tensor:
        """The tracked tokens (and the relative geometry tokens, ``config.relative_tracked``)."""
        cfg, batch = self.config, state.shape[0]
        tracked = tensordict.get(keys.TRACKED, None)
        if tracked is None:
            raise KeyError(f"the policy (observation={cfg.observation!r}) needs the tracked object state at {keys.TRACKED!r}.")
        if tracked.shape[-1] != cfg.tracked_dim:
            raise ValueError(f"{keys.TRACKED}: expected [*B, {cfg.tracked_dim}] (tracked_dim), got {tuple(tracked.shape)}.")
        tracked = tracked.reshape(batch, cfg.tracked_dim).float()
        valid = tensordict.get(keys.TRACKED_VALID, None)  # absent: every report is fresh
        valid = None if valid is None else valid.reshape(batch).bool()
        tokens = self.tracked_embed(self.tracked_normalizer.normalize(tracked), valid)
        if cfg.relative_tracked:
            relative = tracked[:, list(cfg.relative_tracked_dims)] - state[:, list(cfg.relative_state_dims)]
            tokens = torch.cat([tokens, self.relative_embed(self.relative_normalizer.normalize(relative), valid)], dim=1)
        return tokens

    def object_estimate(self, points: torch.Tensor, norm_state: torch.Tensor) -> torch.Tensor:
        """The estimated object frame's reference: the localization head's estimate from each
        view's keypoints ``[N, V, K, 2]``, averaged over ``config.estimate_views``, ``[N, D]`` in
        the labels' normalized units. Detached: the head is trained by the localization loss
        alone, so the action loss cannot move the reference it is measured against."""
        views = list(self.config.estimate_views)
        return self.localization_head(points, norm_state)[:, views].mean(1).detach()

    def locate(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Each view's estimate ``[N, V, D]`` of the object labels (normalized, with gradients) from
        the views and the proprioception of ``tensordict`` (batched ``[N]``) alone: the conv stem's
        keypoints and the localization head, no instruction and no transformer. What the
        localization loss reads on labelled frames (``train``'s ``localization_frames``)."""
        if self.localization_head is None:
            raise ValueError("PrefixEncoder.locate needs the localization head (localization_weight > 0).")
        if not (self.config.keypoints_per_view and isinstance(self.stem, ConvStem)):
            raise ValueError("PrefixEncoder.locate needs keypoints_per_view > 0 and the conv stem.")
        state = tensordict.get(keys.STATE).reshape(-1, self.config.state_dim).float()
        _, points = self._images(tensordict, state.shape[0])
        return self.localization_head(points, self.state_normalizer.normalize(state))

    @torch.no_grad()
    def localize(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Each view's estimate of the object labels ``[N, V, D]`` (metres, the tracked layout) for
        the observations in ``tensordict`` (batched ``[N]``): :meth:`locate` in the labels' units,
        what the diagnostics read (the policy itself reads :meth:`object_estimate`)."""
        estimate = self.locate(tensordict)  # (refuses an encoder without the head)
        return self.localization_head.normalizer.unnormalize(estimate)

    def forward(self, tensordict: TensorDictBase, *, keypoints: bool = False) -> TensorDictBase:
        """Write the prefix KV cache, its mask and the normalized state; with ``keypoints=True``
        also each view's spatial-softmax keypoints at ``("policy", "keypoints")`` (what the
        localization loss reads; needs ``keypoints_per_view > 0`` and the conv stem)."""
        cfg = self.config
        if keypoints and not (cfg.reads_image and cfg.keypoints_per_view and isinstance(self.stem, ConvStem)):
            raise ValueError("PrefixEncoder(keypoints=True) needs the views, keypoints_per_view > 0 and the conv stem.")
        batch_shape = tensordict.batch_size
        state = tensordict.get(keys.STATE).reshape(-1, cfg.state_dim).float()
        n = state.shape[0]
        texts = instruction_texts(tensordict)
        if len(texts) != n:
            raise ValueError(f"got {len(texts)} instructions for a batch of {n}.")
        ids = torch.stack([torch.from_numpy(self.tokenizer.encode(t, strict=True)) for t in texts]).to(state.device)
        ids = ids[:, : cfg.max_text_tokens]
        parts, masks = [], []
        points = None
        norm_state = self.state_normalizer.normalize(state)
        if cfg.reads_image:
            image_tokens, points = self._images(tensordict, n)
            parts.append(image_tokens)
            masks.append(torch.ones(n, len(cfg.cameras) * self.image_tokens, dtype=torch.bool, device=state.device))
        if self.estimate_embed is not None:
            estimate = self.object_estimate(points, norm_state)  # [N, D], normalized
            parts.append(self.estimate_embed(estimate).unsqueeze(1))
            masks.append(torch.ones(n, 1, dtype=torch.bool, device=state.device))
            estimate = self.localization_head.normalizer.unnormalize(estimate)
            tensordict.set(keys.OBJECT_ESTIMATE, estimate.reshape(*batch_shape, estimate.shape[-1]))
        parts.append(self.text_embed(ids) + self.text_pos[: ids.shape[1]])
        masks.append(ids != 0)
        if cfg.reads_state:
            parts.append(self._tracked(tensordict, state))
            masks.append(torch.ones(n, cfg.tracked_tokens + cfg.relative_tokens, dtype=torch.bool, device=state.device))
        if cfg.variant == "pi05":
            # pi0.5 puts the state in the prompt as discretized tokens (256 bins over [-1, 1])
            bins = ((norm_state.clamp(-1, 1) + 1) / 2 * (cfg.state_bins - 1)).round().long()
            parts.append(self.state_embed(bins) + self.state_pos)
            masks.append(torch.ones(n, cfg.state_dim, dtype=torch.bool, device=state.device))
        x = torch.cat(parts, dim=1)
        mask = torch.cat(masks, dim=1)
        cache = []
        for layer in self.layers:
            x, k, v = layer(x, mask)
            cache.append(torch.stack([k, v], dim=1))
        cache.append(torch.stack(self.last_kv(x), dim=1))
        kv = torch.stack(cache, dim=1)  # [N, L, 2, heads, T_p, d]
        tensordict.set(keys.KV_CACHE, kv.reshape(*batch_shape, *kv.shape[1:]))
        tensordict.set(keys.PREFIX_MASK, mask.reshape(*batch_shape, mask.shape[-1]))
        tensordict.set(keys.NORM_STATE, norm_state.reshape(*batch_shape, cfg.state_dim))
        if keypoints:
            tensordict.set(keys.KEYPOINTS, points.reshape(*batch_shape, *points.shape[1:]))
        return tensordict
