"""The prefix encoder: camera views + instruction (+ discretized state for pi05) -> per-layer KV cache."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from tdhd_rl import keys
from tdhd_rl.language import InstructionTokenizer
from tdhd_rl.modules.config import PolicyConfig
from tdhd_rl.modules.layers import EncoderLayer, PrefixKV
from tdhd_rl.modules.normalization import Normalizer

__all__ = ["ConvStem", "SpatialSoftmax", "PrefixEncoder", "instruction_texts"]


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

    def __init__(self, channels: tuple[int, ...], width: int, tokens: int, keypoints: int = 0):
        super().__init__()
        layers, c_in = [], 3
        for c in channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.GroupNorm(min(8, c), c), nn.GELU()]
            c_in = c
        self.body = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(round(tokens ** 0.5))
        self.proj = nn.Linear(c_in, width)
        self.keypoints = SpatialSoftmax(c_in, keypoints) if keypoints else None
        if keypoints:
            self.kp_proj = nn.Linear(2, width)
            self.kp_embed = nn.Parameter(torch.randn(keypoints, width) * 0.02)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """uint8 ``[N, 3, H, W]`` -> ``[N, tokens + keypoints, width]``."""
        x = self.body(image.float() / 127.5 - 1.0)
        tokens = self.proj(self.pool(x).flatten(2).transpose(1, 2))
        if self.keypoints is None:
            return tokens
        return torch.cat([tokens, self.kp_proj(self.keypoints(x)) + self.kp_embed], dim=1)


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
    """Tokenize the views, the instruction and (pi05) the state; run the prefix transformer once;
    write every layer's keys and values (the prefix KV cache) for the action expert.

    Reads ``("observation", "image", <camera>)`` uint8 ``[*B, 3, H, W]`` for each configured
    camera, ``"language_instruction"`` and ``("observation", "state")``. Writes
    ``("policy", "prefix_kv")``, ``("policy", "prefix_mask")`` and ``("policy", "state")``
    (normalized). An optional ``pretrained_stem`` (an ``nn.Module`` mapping ``[N, 3, H, W]``
    uint8 to ``[N, tokens, width]``, loaded from local files) replaces the conv stem.
    """

    def __init__(
        self,
        config: PolicyConfig,
        tokenizer: InstructionTokenizer,
        state_normalizer: Normalizer,
        *,
        pretrained_stem: nn.Module | None = None,
    ):
        super().__init__()
        cfg = self.config = config
        self.tokenizer = tokenizer
        self.state_normalizer = state_normalizer
        self.in_keys = [keys.camera_key(c) for c in cfg.cameras] + [keys.INSTRUCTION, keys.STATE]
        self.out_keys = [keys.KV_CACHE, keys.PREFIX_MASK, keys.NORM_STATE]
        self.stem = pretrained_stem or ConvStem(cfg.stem_channels, cfg.width, cfg.tokens_per_view, cfg.keypoints_per_view)
        self.image_tokens = cfg.tokens_per_view + cfg.keypoints_per_view  #: per view
        self.view_embed = nn.Parameter(torch.zeros(len(cfg.cameras), self.image_tokens, cfg.width))
        self.text_embed = nn.Embedding(tokenizer.vocab_size, cfg.width)
        self.text_pos = nn.Parameter(torch.zeros(cfg.max_text_tokens, cfg.width))
        if cfg.variant == "pi05":
            self.state_embed = nn.Embedding(cfg.state_bins, cfg.width)
            self.state_pos = nn.Parameter(torch.zeros(cfg.state_dim, cfg.width))
        for p in (self.view_embed, self.text_pos) + ((self.state_pos,) if cfg.variant == "pi05" else ()):
            nn.init.normal_(p, std=0.02)
        # depth - 1 full layers, each giving the keys/values of its input, and a last key/value
        # projection of their output: the expert's layer l attends to the prefix at depth l
        self.layers = nn.ModuleList(
            EncoderLayer(cfg.width, cfg.heads, cfg.head_dim, cfg.mlp_ratio) for _ in range(cfg.depth - 1)
        )
        self.last_kv = PrefixKV(cfg.width, cfg.heads, cfg.head_dim)

    @property
    def num_prefix_tokens(self) -> int:
        cfg = self.config
        return len(cfg.cameras) * self.image_tokens + cfg.max_text_tokens + (cfg.state_dim if cfg.variant == "pi05" else 0)

    def _images(self, tensordict: TensorDictBase, batch: int) -> torch.Tensor:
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
        tokens = self.stem(images.flatten(0, 1)).unflatten(0, (batch, len(cfg.cameras)))
        return (tokens + self.view_embed).flatten(1, 2)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.config
        batch_shape = tensordict.batch_size
        state = tensordict.get(keys.STATE).reshape(-1, cfg.state_dim).float()
        n = state.shape[0]
        texts = instruction_texts(tensordict)
        if len(texts) != n:
            raise ValueError(f"got {len(texts)} instructions for a batch of {n}.")
        ids = torch.stack([torch.from_numpy(self.tokenizer.encode(t, strict=True)) for t in texts]).to(state.device)
        ids = ids[:, : cfg.max_text_tokens]
        parts = [self._images(tensordict, n), self.text_embed(ids) + self.text_pos[: ids.shape[1]]]
        masks = [torch.ones(n, len(cfg.cameras) * self.image_tokens, dtype=torch.bool, device=state.device), ids != 0]
        norm_state = self.state_normalizer.normalize(state)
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
        return tensordict
