"""The full flow-matching VLA policy, its training loss, and checkpoints."""
from __future__ import annotations

import copy
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential
from tensordict.utils import unravel_key
from torch import nn

from tdhd_rl import keys
from tdhd_rl.language import InstructionTokenizer
from tdhd_rl.modules.action_expert import ActionExpert
from tdhd_rl.modules.config import PolicyConfig
from tdhd_rl.modules.localization import localization_loss
from tdhd_rl.modules.normalization import ActionFrame, Normalizer, stats_group
from tdhd_rl.modules.prefix_encoder import PrefixEncoder
from tdhd_rl.modules.sampler import FlowMatchingSampler
from tdhd_rl._io import atomic_path, on_cpu
from tdhd_rl._validation import check_int

__all__ = ["PADDING_MODES", "FlowMatchingLoss", "FlowMatchingPolicy", "checkpoint_config", "load_policy", "make_policy", "save_policy"]


class FlowMatchingPolicy(TensorDictSequential):
    """``TensorDictSequential(PrefixEncoder, FlowMatchingSampler)``: observations in torchrl's
    canonical VLA layout in, ``("vla_action", "samples")`` ``[*B, K, H, A]`` (normalized) out.

    Put a horizon strategy after it (``TDHDTransform``, ``FixedHorizon``) and then
    :class:`UnnormalizeChunk`, or the strategy + executor in the env stack: both are built by
    :mod:`tdhd_rl.transforms.execution_stack`, which also sets the number of samples K the
    strategy needs (:meth:`set_num_samples`). The chunk is unnormalized only after the strategy
    has measured the divergence.

    Its output holds the input's entries plus the sampler's (``("vla_action", "samples")``,
    ``("vla_action", "noise")``, ``("vla_action", "chunk")``): the encoder's intermediates
    (``keys.POLICY_INTERNALS``: the prefix KV cache, its mask and the normalized state, ~130 KB
    per env and chunk for the shipped policy) are dropped (``selected_out_keys``), so they do
    not ride through ``env.step``, a collector's batches or a replay buffer.
    :class:`FlowMatchingLoss` calls the encoder and the expert directly.
    """

    def __init__(self, config: PolicyConfig, encoder: PrefixEncoder, sampler: FlowMatchingSampler, action_normalizer: Normalizer):
        super().__init__(encoder, sampler, selected_out_keys=self._outputs(encoder, sampler))
        self.config = config
        self.action_normalizer = action_normalizer
        #: which action dims are predicted relative to the state or the tracked object
        #: (``config.delta_action_dims``, ``config.delta_reference``)
        self.action_frame = ActionFrame(config.delta_action_dims, config.delta_state_dims, config.delta_reference)

    @staticmethod
    def _outputs(encoder: PrefixEncoder, sampler) -> list:
        """What the policy returns: the sampler's outputs, and the object estimate a chunk in the
        estimated object frame is relative to (the unnormalizer reads it)."""
        return list(sampler.out_keys) + ([keys.OBJECT_ESTIMATE] if keys.OBJECT_ESTIMATE in encoder.out_keys else [])

    @property
    def encoder(self) -> PrefixEncoder:
        return self.module[0]

    @property
    def sampler(self) -> FlowMatchingSampler:
        return self.module[1]

    @property
    def tokenizer(self) -> InstructionTokenizer:
        return self.encoder.tokenizer

    @property
    def observation(self) -> str:
        """The observation mode it reads (``config.observation``: "image", "state", "image+state")."""
        return self.config.observation

    @property
    def horizon(self) -> int:
        """Chunk length H (``config.horizon``)."""
        return self.config.horizon

    @property
    def num_samples(self) -> int:
        """K: trajectories sampled per chunk."""
        return self.sampler.num_samples

    def set_num_samples(self, num_samples: int) -> FlowMatchingPolicy:
        """Sample ``num_samples`` trajectories per chunk from now on; returns the policy.

        The one way a horizon strategy tells the policy what it needs:
        ``policy.set_num_samples(strategy.num_samples)`` (K = 2 for TDHD, 1 for the cheap
        fixed-horizon baseline). :func:`~tdhd_rl.transforms.execution_stack` and
        :func:`~tdhd_rl.transforms.gated_policy` call it. The checkpoint's ``config.num_samples``
        is only the default."""
        self.sampler.num_samples = check_int("num_samples", num_samples, minimum=1)
        return self

    #: outputs the policy writes only when a strategy asks for them (:meth:`set_extra_outputs`)
    EXTRA_OUTPUTS = (keys.CLEAN_ESTIMATES,)

    @property
    def extra_outputs(self) -> tuple:
        """The optional outputs it writes now (a subset of :attr:`EXTRA_OUTPUTS`)."""
        return (keys.CLEAN_ESTIMATES,) if self.sampler.clean_estimates else ()

    def set_extra_outputs(self, extra=()) -> FlowMatchingPolicy:
        """Write exactly these optional outputs from now on (none by default); returns the policy.

        The way a strategy asks for more than the samples, beside :meth:`set_num_samples`:
        ``("vla_action", "clean_estimates")`` ``[*B, K, 2, H, A]`` (the clean-action estimates of
        the last two Euler steps, :class:`~tdhd_rl.transforms.DenoisingSpreadGate`). The samples
        are the same with or without. :func:`~tdhd_rl.transforms.configure_policy` calls it with
        ``strategy.policy_outputs``."""
        extra = [unravel_key(k) for k in extra]
        unknown = [k for k in extra if k not in self.EXTRA_OUTPUTS]
        if unknown:
            raise ValueError(
                f"{type(self).__name__} can write the extra outputs {list(self.EXTRA_OUTPUTS)}, not {unknown}."
            )
        self.sampler.set_clean_estimates(keys.CLEAN_ESTIMATES in extra)
        # the sequence returns only its selected keys (the sampler's): the estimates travel when
        # asked for, and a policy asked for nothing new keeps its keys untouched
        outputs = self._outputs(self.encoder, self.sampler)
        if list(self.out_keys) != outputs:
            self.out_keys = outputs
        return self

    @property
    def inpainting_guidance(self) -> float | None:
        """The clipping weight beta of the sampler's inpainting guidance, None when it is off."""
        return self.sampler.max_guidance_weight

    def set_inpainting_guidance(self, max_guidance_weight: float | None) -> FlowMatchingPolicy:
        """Real-time chunking's soft-masked inpainting guidance from now on, clipped at
        ``max_guidance_weight`` (beta; None: off, the default); returns the policy.

        On, the policy reads ``("rtc", "target")`` and ``("rtc", "weights")`` beside the
        observations (what :class:`~tdhd_rl.transforms.RealTimeChunking` writes in the env stack;
        :func:`~tdhd_rl.transforms.execution_stack` calls this for it) and every Euler step
        costs one more backward pass through the expert. Off, the chunks are the unguided ones,
        bit for bit."""
        self.sampler.set_inpainting_guidance(max_guidance_weight)
        base = [k for k in self.in_keys if k not in self.sampler.GUIDANCE_KEYS]
        self.in_keys = base + (list(self.sampler.GUIDANCE_KEYS) if max_guidance_weight is not None else [])
        return self

    @property
    def compiled(self) -> bool:
        """Whether the denoiser's per-step head runs through ``torch.compile`` (:meth:`set_compiled`)."""
        return self.sampler.expert.compiled

    def set_compiled(self, enabled: bool) -> FlowMatchingPolicy:
        """Run the denoiser's per-step head (the ten calls of an Euler or DDIM loop) through
        ``torch.compile`` from now on, or stop; returns the policy (:mod:`~tdhd_rl.modules.compiled`).

        The first chunk of each batch shape compiles (tens of seconds on a CPU); the chunks agree
        with the eager ones to float32 rounding, not bit for bit. Evaluate's and deploy's
        ``compile=true`` and ``benchmarks/policy_latency.py --compile`` call it."""
        self.sampler.expert.set_compiled(enabled)
        return self

    def unnormalizer(self, **kwargs):
        """A :class:`~tdhd_rl.transforms.UnnormalizeChunk` with a copy of this policy's action
        statistics and action frame (relative dims are made absolute against the observed state).

        A copy, not the policy's own modules: the unnormalizer runs in the env's execution stack,
        on the env's device, so moving the policy to a GPU (or ``TransformedEnv`` moving the stack
        to the env's device) must not move the other."""
        from tdhd_rl.transforms.unnormalize import UnnormalizeChunk

        return UnnormalizeChunk(copy.deepcopy(self.action_normalizer), action_frame=copy.deepcopy(self.action_frame),
                                instructions=self.config.stats_instructions, **kwargs)


def make_policy(
    config: PolicyConfig | dict | None = None,
    *,
    action_stats: dict | None = None,
    state_stats: dict | None = None,
    tracked_stats: dict | None = None,
    relative_stats: dict | None = None,
    label_stats: dict | None = None,
    tokenizer: InstructionTokenizer | None = None,
    seed: int | None = None,
    pretrained_stem: nn.Module | None = None,
) -> FlowMatchingPolicy:
    """Build the policy. ``config`` may be a :class:`PolicyConfig` or a dict of its fields (a
    Hydra ``conf/policy/*.yaml``). Statistics default to identity normalization;
    ``tracked_stats`` (of ``("observation", "tracked")``) only with "state" in
    ``config.observation``; ``label_stats`` (of ``("labels", "objects")``) only with a
    localization head (``config.localization_weight > 0``). ``tokenizer``
    (required) is the vocabulary of the instructions the policy will read: it is part of the
    policy (a checkpoint stores it; training builds it from the demonstrations' instructions),
    so the policy never embeds ids from another vocabulary. For the task suites:
    ``InstructionTokenizer(tdhd_rl.envs.tasks.instructions())``. ``seed`` seeds the weights and
    the sampler's generator."""
    if config is None:
        config = PolicyConfig()
    elif not isinstance(config, PolicyConfig):
        config = PolicyConfig(**{k: v for k, v in dict(config).items() if k != "_target_"})
    if seed is not None:
        torch.manual_seed(seed)  # weight initialization only; sampling uses its own generator
    if not isinstance(tokenizer, InstructionTokenizer):
        raise ValueError(
            f"make_policy needs tokenizer=InstructionTokenizer(<the instructions it will read>), got {tokenizer!r}; "
            "for the task suites: InstructionTokenizer(tdhd_rl.envs.tasks.instructions())."
        )
    state_norm = Normalizer(config.state_dim, config.normalization, state_stats)
    if config.stage_stats and not config.stats_instructions:
        raise ValueError("stage_stats=True needs stats_instructions, the instruction of each stage (python -m tdhd_rl.train "
                         "fills them from the suite).")
    action_norm = Normalizer(config.action_dim, config.normalization, action_stats,
                             groups=len(config.stats_instructions) if config.stage_stats else 0)
    if tracked_stats is not None and not config.reads_state:
        raise ValueError(f"tracked_stats given but observation={config.observation!r} does not read the tracked state.")
    tracked_norm = Normalizer(config.tracked_dim, config.normalization, tracked_stats) if config.reads_state else None
    if relative_stats is not None and not config.relative_tracked:
        raise ValueError("relative_stats given but the config has relative_tracked=False.")
    relative_norm = (Normalizer(len(config.relative_state_dims), config.normalization, relative_stats)
                     if config.relative_tracked else None)
    if label_stats is not None and not config.localization:
        raise ValueError("label_stats given but the config has no localization head (localization_weight = 0).")
    label_norm = Normalizer(config.localization_dim, config.normalization, label_stats) if config.localization else None
    encoder = PrefixEncoder(config, tokenizer, state_norm, tracked_normalizer=tracked_norm,
                            relative_normalizer=relative_norm, label_normalizer=label_norm, pretrained_stem=pretrained_stem)
    generator = torch.Generator()
    if seed is not None:
        generator.manual_seed(seed)
    if config.diffusion:  # the paper's diffusion baselines: DDPM-trained, DDIM-sampled (docs/policy.md)
        from tdhd_rl.modules.diffusion import DDIMSampler, make_denoiser, make_schedulers

        sampler = DDIMSampler(make_denoiser(config), make_schedulers(config)[1], num_samples=config.num_samples,
                              eps=config.eps, num_steps=config.num_steps, generator=generator)
    else:
        sampler = FlowMatchingSampler(
            ActionExpert(config), num_samples=config.num_samples, eps=config.eps, num_steps=config.num_steps, generator=generator
        )
    return FlowMatchingPolicy(config, encoder, sampler, action_norm)


PADDING_MODES = ("mask", "hold")  #: what FlowMatchingLoss does with the steps past an episode end


class FlowMatchingLoss(nn.Module):
    """Flow-matching BC loss: ``x_tau = tau z + (1 - tau) A``, target ``z - A`` (or, with
    ``config.prediction = "sample"``, the clean chunk ``A`` itself), MSE over the valid chunk
    steps: ``"action_is_pad"`` marks the steps past an episode end, which repeat the
    episode's last action as expert input and are left out of the loss. With delta actions
    (``config.delta_action_dims``) the target is taken relative to the frame's reference: the
    measured state, the tracked object, or (``delta_reference="estimate"``) the encoder's object
    estimate for this sample. ``tau ~ Beta(a, b) * 0.999 + 0.001`` with ``(a, b) =
    config.time_beta`` (openpi: (1.5, 1)).

    Reads the observation keys, ``("vla_action", "chunk")`` (unnormalized target actions
    ``[B, H, A]``) and optionally ``"action_is_pad"`` ``[B, H]``; returns ``TensorDict(loss=...)``.

    A policy with a localization head (``config.localization_weight > 0``) also reads
    ``("labels", "objects")`` ``[B, D]``; its loss is ``flow + localization_weight *
    localization`` (:func:`~tdhd_rl.modules.localization.localization_loss`), and the output
    carries both terms (``loss_flow``, ``loss_localization``) and each view's estimate
    (``localization_prediction``, ``[B, V, D]``, normalized; ``localization_errors`` turns it
    into errors per labelled entry).

    ``padding="hold"`` trains the padded steps too, with the held last action as their target
    (Diffusion Policy's edge padding): at inference every chunk step is sampled, and a step the
    loss never saw is unconstrained, yet the valid steps attend to it. With episodes not much
    longer than H (most samples padded) masking leaves a large part of every chunk free.
    """

    def __init__(self, policy: FlowMatchingPolicy, *, padding: str = "mask", generator: torch.Generator | None = None,
                 state_noise: float = 0.0):
        super().__init__()
        if padding not in PADDING_MODES:
            raise ValueError(f"padding must be one of {PADDING_MODES}, got {padding!r}.")
        if not float(state_noise) >= 0.0:
            raise ValueError(f"state_noise must be >= 0 (in units of each proprioception dim's std), got {state_noise!r}.")
        self.policy = policy
        self.padding = padding
        self.state_noise = float(state_noise)
        a, b = policy.config.time_beta
        self.time_dist = torch.distributions.Beta(torch.tensor(a), torch.tensor(b))
        self.generator = generator

    def chunk_error(self, td: TensorDictBase, target: torch.Tensor) -> torch.Tensor:
        """The squared error ``[B, H]`` (mean over action dims) of the family's objective on the
        normalized target chunks ``[B, 1, H, A]``, given the encoder's output ``td``: here the
        flow-matching one, at ``tau ~ Beta(a, b) * 0.999 + 0.001``."""
        policy, n = self.policy, target.shape[0]
        noise = torch.randn(target.shape, generator=self.generator).to(target)
        u = torch.rand(n, 1, generator=self.generator)
        # inverse-CDF draw of Beta(a, 1) keeps the generator in charge when b = 1
        a, b = policy.config.time_beta
        tau = (u ** (1.0 / a) if b == 1.0 else self.time_dist.sample((n, 1))).to(target) * 0.999 + 0.001
        x_tau = tau[..., None, None] * noise + (1 - tau[..., None, None]) * target
        kv = td.get(keys.KV_CACHE)
        out = policy.sampler.expert(x_tau, tau, kv, td.get(keys.PREFIX_MASK), td.get(keys.NORM_STATE), head=True)
        # the head's target: the velocity z - A, or (prediction "sample") the clean chunk A
        goal = target if policy.config.prediction == "sample" else noise - target
        return (out - goal).pow(2).mean(-1).squeeze(1)  # [B, H]

    def _encoder_inputs(self, batch: TensorDictBase) -> TensorDictBase:
        """The encoder's keys of ``batch``; with ``state_noise > 0`` its proprioception plus
        Gaussian noise of ``state_noise`` times each dim's std over the demonstrations (the state
        normalizer's), drawn from the loss's generator. Only the encoder's copy is noised: the
        target chunk's frame (delta actions) stays relative to the measured state."""
        inputs = self.policy.encoder.in_keys
        td = batch.select(*inputs, strict=False).copy()
        if self.state_noise and keys.STATE in td.keys(True):
            td.set(keys.STATE, self.policy.encoder.state_normalizer.jitter(td.get(keys.STATE), self.state_noise, self.generator))
        return td

    def forward(self, batch: TensorDictBase) -> TensorDict:
        policy = self.policy
        head = policy.encoder.localization_head
        td = policy.encoder(self._encoder_inputs(batch), keypoints=head is not None)
        # the frame's reference: the measured state, the tracked object or the encoder's estimate of it
        reference = td.get(keys.OBJECT_ESTIMATE) if policy.action_frame.reference == "estimate" else batch.get(keys.TRACKED, None)
        chunk = policy.action_frame.to_delta(batch.get(keys.CHUNK).float(), batch.get(keys.STATE, None), reference)
        group = stats_group(batch, policy.config.stats_instructions, where="FlowMatchingLoss")
        target = policy.action_normalizer.normalize(chunk, group)  # [B, H, A]
        n = target.shape[0]
        pad = batch.get(keys.ACTION_IS_PAD, None)
        valid = torch.ones(target.shape[:2], dtype=torch.bool, device=target.device) if pad is None else ~pad.reshape(target.shape[:2])
        if pad is not None:
            # steps past the episode end repeat its last action (what the expert tokens see as
            # input) and are left out of the loss
            last = (valid.sum(-1) - 1).clamp_min(0)
            held = target.gather(1, last.view(n, 1, 1).expand(n, 1, target.shape[-1]))
            target = torch.where(valid.unsqueeze(-1), target, held)
            if self.padding == "hold":
                valid = torch.ones_like(valid)
        err = self.chunk_error(td, target.unsqueeze(1))  # one sample per example: K = 1
        loss = (err * valid).sum() / valid.sum().clamp_min(1)
        if head is None:
            return TensorDict({"loss": loss, "step_error": err.detach()}, batch_size=[])
        labels = batch.get(keys.OBJECT_LABELS, None)
        if labels is None:
            raise KeyError(
                f"the policy has a localization head (localization_weight={policy.config.localization_weight}) but the "
                f"batch has no {keys.OBJECT_LABELS}: train on demonstrations that record them (python -m tdhd_rl.collect "
                f"stores /labels/objects) or set policy.localization_weight=0."
            )
        prediction = head(td.get(keys.KEYPOINTS), td.get(keys.NORM_STATE))
        loc = localization_loss(head, prediction, labels)
        return TensorDict({
            "loss": loss + policy.config.localization_weight * loc, "loss_flow": loss.detach(), "loss_localization": loc.detach(),
            "step_error": err.detach(), "localization_prediction": prediction.detach(),
        }, batch_size=[])


def make_loss(policy: FlowMatchingPolicy, *, padding: str = "mask", generator: torch.Generator | None = None,
              state_noise: float = 0.0) -> FlowMatchingLoss:
    """The training loss of ``policy``'s family: :class:`FlowMatchingLoss` (flow) or
    :class:`~tdhd_rl.modules.diffusion.DiffusionLoss` (rdt, octo)."""
    if policy.config.diffusion:
        from tdhd_rl.modules.diffusion import DiffusionLoss

        return DiffusionLoss(policy, padding=padding, generator=generator, state_noise=state_noise)
    return FlowMatchingLoss(policy, padding=padding, generator=generator, state_noise=state_noise)


# -- checkpoints ------------------------------------------------------------------------------------
def save_policy(policy: FlowMatchingPolicy, path: str | Path, *, extra: dict | None = None) -> Path:
    """Write config (its observation mode and tracked_dim included), tokenizer vocabulary,
    normalization stats (of the tracked state too, in the state modes) and weights (atomically).

    The file holds tensors, numbers, strings, lists and dicts only, so :func:`load_policy` reads
    it with ``torch.load(weights_only=True)``: no arbitrary pickle on load. Its tensors are on
    the CPU whatever device the policy is on, so a GPU-trained policy loads anywhere."""
    path = Path(path)
    payload = {
        "format": "tdhd_rl.policy/1",
        "config": policy.config.to_dict(),
        "tokenizer": {"words": list(policy.tokenizer.words), "length": policy.tokenizer.length},
        "action_stats": on_cpu(policy.action_normalizer.stats()),
        "state_stats": on_cpu(policy.encoder.state_normalizer.stats()),
        "tracked_stats": None if policy.encoder.tracked_normalizer is None else on_cpu(policy.encoder.tracked_normalizer.stats()),
        "relative_stats": None if policy.encoder.relative_normalizer is None else on_cpu(policy.encoder.relative_normalizer.stats()),
        "label_stats": None if policy.encoder.localization_head is None else on_cpu(policy.encoder.localization_head.normalizer.stats()),
        "state_dict": on_cpu(policy.state_dict()),
        "extra": extra or {},
    }
    with atomic_path(path, suffix=".tmp") as tmp:
        torch.save(payload, tmp)
    return path


def load_policy(path: str | Path, *, pretrained_stem: nn.Module | None = None) -> FlowMatchingPolicy:
    """Rebuild a policy saved by :func:`save_policy`. A policy trained with a pretrained stem
    needs the same (untrained) stem module passed again; its weights come from the file. A
    checkpoint written before the observation modes (no ``observation`` in its config) reads
    ``"image"``."""
    payload = _read_checkpoint(path)
    tok = payload["tokenizer"]
    tokenizer = InstructionTokenizer(tok["words"], length=tok["length"])
    policy = make_policy(
        PolicyConfig(**payload["config"]), action_stats=payload["action_stats"],
        state_stats=payload["state_stats"], tracked_stats=payload.get("tracked_stats"),
        relative_stats=payload.get("relative_stats"), label_stats=payload.get("label_stats"), tokenizer=tokenizer,
        pretrained_stem=pretrained_stem,
    )
    policy.load_state_dict(payload["state_dict"])
    return policy


def _read_checkpoint(path) -> dict:
    payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    if payload.get("format") != "tdhd_rl.policy/1":
        raise ValueError(f"{path}: not a tdhd_rl policy checkpoint (format {payload.get('format')!r}).")
    return payload


def checkpoint_config(path: str | Path) -> PolicyConfig:
    """The :class:`PolicyConfig` a checkpoint was saved with, without building the policy (an
    app that only needs its observation mode, e.g. to build the env it needs)."""
    return PolicyConfig(**_read_checkpoint(path)["config"])
