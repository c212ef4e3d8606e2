"""The diffusion baselines of the paper's Table I (RDT-style, Octo-style): DDPM noise-prediction
training and deterministic DDIM sampling of K nearby noises from one prefix, in one batch.

The noise schedule is diffusers' (``DDPMScheduler`` for training, ``DDIMScheduler`` built from
the same configuration for sampling), not written here. With ``eta = 0`` DDIM is a deterministic
map from the initial noise ``x_T`` to the chunk, so TDHD's two-noise divergence applies as it does
to the flow's ODE: :class:`DDIMSampler` draws ``z_k = z_1 + eps eta_k`` exactly as
:class:`~tdhd_rl.modules.sampler.FlowMatchingSampler` does (it is that sampler with another
integration) and writes the same keys, so every strategy reads it unchanged.

Two denoisers, both with the action expert's interface (``time_conditioning``, ``context``,
``head``, and ``forward(x, tau, kv, prefix_mask, state, head=True)`` for the loss):

- ``family="rdt"``: :class:`~tdhd_rl.modules.action_expert.ActionExpert` itself, a transformer
  over the H chunk tokens whose every layer attends to the prefix encoder's keys and values of
  the same depth and whose time enters through adaptive norms (``variant="pi05"``; DiT's
  adaLN), its head predicting the noise. RDT (Liu et al. 2024) interleaves self-attention and
  cross-attention to the condition tokens; here the two are one softmax over
  ``[prefix | chunk]`` keys, the pi0 expert's joint attention.
- ``family="octo"``: :class:`OctoHead`, Octo's (Octo Model Team 2024) readout tokens, which
  attend to the prefix at every layer (the observation tokens never attend to them), pooled into
  one embedding, and a residual MLP diffusion head (Octo's ``MLPResNet``) over the flattened
  noisy chunk, the embedding and the timestep's embedding.

The timestep ``t`` in ``[0, T)`` enters each denoiser as ``t / T`` through the same sinusoidal
embedding as the flow time.
"""
from __future__ import annotations

import torch
from torch import nn

from tdhd_rl import keys
from tdhd_rl.modules.compiled import CompilableHead
from tdhd_rl.modules.config import PolicyConfig
from tdhd_rl.modules.layers import ExpertLayer, RMSNorm, time_embedding
from tdhd_rl.modules.policy import FlowMatchingLoss
from tdhd_rl.modules.sampler import FlowMatchingSampler

__all__ = ["DDIMSampler", "DiffusionLoss", "OctoHead", "ddim_integrate", "make_denoiser", "make_schedulers"]


def make_schedulers(config: PolicyConfig):
    """``(DDPMScheduler, DDIMScheduler)`` of ``config``'s schedule: ``diffusion_timesteps``
    training steps of ``beta_schedule``, epsilon prediction, no clipping (the actions are
    normalized, not bounded); the DDIM one set to ``num_steps`` inference steps."""
    from diffusers import DDIMScheduler, DDPMScheduler

    ddpm = DDPMScheduler(num_train_timesteps=config.diffusion_timesteps, beta_schedule=config.beta_schedule,
                         prediction_type="epsilon", clip_sample=False)
    ddim = DDIMScheduler.from_config(ddpm.config)
    ddim.set_timesteps(config.num_steps)
    return ddpm, ddim


class _ResBlock(nn.Module):
    """Octo's MLPResNet block: LayerNorm, Dense(4 d), swish, Dense(d), residual."""

    def __init__(self, width: int):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, 4 * width), nn.SiLU(), nn.Linear(4 * width, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.net(x)


class OctoHead(CompilableHead, nn.Module):
    """Octo-style denoiser: readout tokens over the prefix, then a residual MLP over the chunk.

    ``context`` runs ``readout_tokens`` learned tokens through ``depth`` layers, each attending to
    the prefix keys/values of its depth (and to the readouts), once per chunk; their mean (plus,
    for ``variant="pi0"``, whose state is not in the prefix, the embedded state) is the
    observation embedding. ``head`` predicts the noise of the flattened chunk from it, the
    timestep's embedding and the noisy chunk."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        cfg = self.config = config
        w = cfg.expert_width
        self.readouts = nn.Parameter(torch.randn(cfg.readout_tokens, w) * 0.02)
        self.layers = nn.ModuleList(ExpertLayer(w, cfg.heads, cfg.head_dim, cfg.expert_mlp_ratio, None) for _ in range(cfg.depth))
        self.norm = RMSNorm(w)
        self.state_in = nn.Linear(cfg.state_dim, w) if cfg.variant == "pi0" else None
        self.time_mlp = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w))
        chunk = cfg.horizon * cfg.action_dim
        self.inp = nn.Linear(chunk + 2 * w, cfg.octo_hidden)
        self.blocks = nn.Sequential(*[_ResBlock(cfg.octo_hidden) for _ in range(cfg.octo_blocks)], nn.SiLU())
        self.out = nn.Linear(cfg.octo_hidden, chunk)

    def forward(self, x, tau, kv, prefix_mask, state=None, *, head: bool = True):
        """The predicted noise ``[B, K, H, A]`` at ``x`` ``[B, K, H, A]`` and ``tau = t / T`` ``[B, K]``
        (``head`` is the action expert's call signature: this head only predicts the noise)."""
        batch, samples = x.shape[:2]
        cond = self.time_conditioning(tau.expand(batch, samples).reshape(-1))
        out = self.head(x.flatten(0, 1), cond, self.context(kv, prefix_mask, state, samples))
        return out.unflatten(0, (batch, samples))

    def time_conditioning(self, tau: torch.Tensor) -> torch.Tensor:
        """``[*T]`` -> ``[*T, w]``: the timestep's embedding."""
        return self.time_mlp(time_embedding(tau, self.config.expert_width))

    def context(self, kv, prefix_mask, state, num_samples: int) -> torch.Tensor:
        """The observation embedding ``[B x num_samples, w]`` from the prefix cache ``[B, L, 2,
        heads, T_p, d]``, its mask ``[B, T_p]`` and the normalized state ``[B, state_dim]``."""
        cfg = self.config
        batch, readouts = kv.shape[0], cfg.readout_tokens
        bias = torch.zeros(batch, kv.shape[-2] + readouts, device=kv.device, dtype=kv.dtype)
        bias[:, : kv.shape[-2]].masked_fill_(~prefix_mask, float("-inf"))
        bias = bias[:, None, None].expand(batch, cfg.heads, 1, -1).reshape(batch * cfg.heads, 1, -1)
        tokens = self.readouts.expand(batch, -1, -1)
        for layer, prefix_kv in zip(self.layers, kv.permute(1, 2, 0, 3, 4, 5).unbind(0)):  # [2, B, heads, T_p, d]
            tokens = layer(tokens, prefix_kv, bias)
        embedding = self.norm(tokens).mean(1)
        if self.state_in is not None:
            embedding = embedding + self.state_in(state)
        return embedding.repeat_interleave(num_samples, dim=0)  # trajectory-major, as the samples are laid out

    def eager_head(self, x, cond, context: torch.Tensor) -> torch.Tensor:
        """``x`` ``[N, H, A]``, ``cond`` ``[N, w]`` or ``[w]`` (one timestep for all), ``context``
        ``[N, w]`` -> the predicted noise ``[N, H, A]`` (:meth:`head` runs it, compiled or not)."""
        cond = cond.expand(x.shape[0], -1)
        h = self.inp(torch.cat([x.flatten(1), context, cond], dim=-1))
        return self.out(self.blocks(h)).view_as(x)


def make_denoiser(config: PolicyConfig) -> nn.Module:
    """The family's noise predictor: the action expert (rdt) or :class:`OctoHead` (octo)."""
    from tdhd_rl.modules.action_expert import ActionExpert

    if config.family == "rdt":
        return ActionExpert(config)
    if config.family == "octo":
        return OctoHead(config)
    raise ValueError(f"make_denoiser: family={config.family!r} is not a diffusion family.")


def ddim_integrate(denoiser: nn.Module, scheduler, noise, kv, prefix_mask, state, *, clean_estimates: int = 0):
    """Deterministic DDIM (``eta = 0``) from ``x_T`` = ``noise`` ``[B, K, H, A]`` to the chunks,
    over ``scheduler.timesteps`` (a diffusers ``DDIMScheduler`` set to its inference steps). The
    time conditioning is computed for every step at once and the prefix context once, as the
    Euler loop does. With ``clean_estimates = n`` it also returns the scheduler's predicted clean
    chunks ``x0_hat`` of the last ``n`` steps ``[B, K, n, H, A]``."""
    batch, samples = noise.shape[:2]
    timesteps = scheduler.timesteps
    if clean_estimates > len(timesteps):
        raise ValueError(f"clean_estimates must be in [0, {len(timesteps)}] (the DDIM steps), got {clean_estimates}.")
    conds = denoiser.time_conditioning(timesteps.to(noise.device, noise.dtype) / scheduler.config.num_train_timesteps)
    context = denoiser.context(kv, prefix_mask, state, samples)
    x = noise.flatten(0, 1)
    first, estimates = len(timesteps) - clean_estimates, []
    for n, t in enumerate(timesteps):
        step = scheduler.step(denoiser.head(x, conds[n], context), t, x, eta=0.0)
        if n >= first:
            estimates.append(step.pred_original_sample)
        x = step.prev_sample
    x = x.unflatten(0, (batch, samples))
    if not clean_estimates:
        return x
    return x, torch.stack(estimates, dim=1).unflatten(0, (batch, samples))


class DDIMSampler(FlowMatchingSampler):
    """The K-noise sampler of the diffusion families: the nearby noises, the keys and the
    interface of :class:`~tdhd_rl.modules.sampler.FlowMatchingSampler`, integrated by
    deterministic DDIM (:func:`ddim_integrate`) instead of the Euler loop. The clean estimates
    (the denoising-spread gate) are DDIM's predicted clean chunks of the last two steps;
    real-time chunking's inpainting guidance is the flow family's and is refused."""

    def __init__(self, denoiser: nn.Module, scheduler, *, num_samples: int, eps: float, num_steps: int,
                 generator: torch.Generator | None = None):
        super().__init__(denoiser, num_samples=num_samples, eps=eps, num_steps=num_steps, generator=generator)
        self.scheduler = scheduler

    def set_inpainting_guidance(self, max_guidance_weight: float | None) -> DDIMSampler:
        if max_guidance_weight is not None:
            raise ValueError(
                f"real-time chunking's inpainting guidance steers the flow's velocity; family={self.expert.config.family!r} "
                f"samples with DDIM and has none: use a strategy without rtc for this policy."
            )
        return super().set_inpainting_guidance(None)

    def integrate(self, noise, kv, prefix_mask, state, *, clean_estimates: int = 0, guidance=None):
        # guidance is always None: set_inpainting_guidance refuses to turn it on
        return ddim_integrate(self.expert, self.scheduler, noise, kv, prefix_mask, state, clean_estimates=clean_estimates)


class DiffusionLoss(FlowMatchingLoss):
    """DDPM's noise-prediction loss for the diffusion families: ``t ~ U{0..T-1}``,
    ``x_t = sqrt(abar_t) A + sqrt(1 - abar_t) z`` (diffusers' ``DDPMScheduler.add_noise``), the
    denoiser's predicted noise against ``z``, squared error over the valid chunk steps. Targets,
    padding and the localization term are :class:`FlowMatchingLoss`'s."""

    def __init__(self, policy, *, padding: str = "mask", generator: torch.Generator | None = None, state_noise: float = 0.0):
        super().__init__(policy, padding=padding, generator=generator, state_noise=state_noise)
        if not policy.config.diffusion:
            raise ValueError(f"DiffusionLoss trains family rdt or octo, got family={policy.config.family!r}.")
        self.ddpm = make_schedulers(policy.config)[0]

    def chunk_error(self, td, target: torch.Tensor) -> torch.Tensor:
        policy, n = self.policy, target.shape[0]
        noise = torch.randn(target.shape, generator=self.generator).to(target)
        t = torch.randint(0, self.ddpm.config.num_train_timesteps, (n,), generator=self.generator)
        x_t = self.ddpm.add_noise(target.flatten(1), noise.flatten(1), t).view_as(target)
        tau = (t.to(target) / self.ddpm.config.num_train_timesteps).view(n, 1)
        out = policy.sampler.expert(x_t, tau, td.get(keys.KV_CACHE), td.get(keys.PREFIX_MASK), td.get(keys.NORM_STATE), head=True)
        return (out - noise).pow(2).mean(-1).squeeze(1)  # [B, H]

