"""The batched flow-matching sampler: K nearby noises, one velocity field, one batch."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from tdhd_rl import keys
from tdhd_rl._validation import check_int
from tdhd_rl.modules.action_expert import ActionExpert
from tdhd_rl.modules.inpainting import guided_velocity

__all__ = ["FlowMatchingSampler", "euler_integrate", "flow_times"]


def flow_times(num_steps: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """The Euler schedule ``[num_steps]``: ``tau_0 = 1``, ``tau_i = tau_{i-1} + dt`` with
    ``dt = -1 / num_steps``, accumulated in ``dtype`` (openpi ``sample_actions``)."""
    dt = -1.0 / num_steps
    tau = torch.ones((), device=device, dtype=dtype)
    taus = []
    for _ in range(num_steps):
        taus.append(tau)
        tau = tau + dt
    return torch.stack(taus)


def euler_integrate(expert: ActionExpert, noise, kv, prefix_mask, state, num_steps: int, *, clean_estimates: int = 0,
                    guidance: tuple | None = None):
    """Integrate ``dx/dtau = v(x, tau)`` from ``tau = 1`` (noise ``[B, K, H, A]``) to ``tau = 0``
    (actions) with ``num_steps`` Euler steps (openpi ``sample_actions``: ``dt = -1 / num_steps``).

    The schedule is fixed, so the expert's time conditioning is computed for all steps at once
    and its prefix context once; each step runs only the part of the expert that depends on
    ``x``. The prefix cache is only read; nothing is mutated between steps.

    With ``clean_estimates = n > 0`` it also returns the clean-action estimates of the last ``n``
    Euler steps, ``x0_hat = x_tau - tau * v(x_tau, tau)`` (the training target is ``v = z - A``
    on ``x_tau = tau z + (1 - tau) A``, so ``x0_hat`` is the chunk the velocity points at), as
    ``(actions, estimates)`` with estimates ``[B, K, n, H, A]`` in step order. They are read off
    the velocities the loop computes anyway: the actions are bit for bit those without them.

    With ``guidance = (target [B, H, A], weights [B, H], max_guidance_weight)`` every Euler step
    adds real-time chunking's soft-masked inpainting guidance to the velocity
    (:func:`~tdhd_rl.modules.inpainting.guided_velocity`: the K samples of an env are all guided to
    its target): one extra backward pass through the expert per step. ``guidance=None`` (the
    default) runs the unguided loop, unchanged; so does a batch whose weights are all zero. The
    clean estimates are the model's (``x_tau - tau * v`` with the unguided ``v``)."""
    if guidance is not None and torch.is_inference_mode_enabled():
        # autograd needs tensors made outside inference mode: run the loop on copies
        with torch.inference_mode(False), torch.no_grad():
            copy = lambda t: t.clone() if isinstance(t, torch.Tensor) else t  # noqa: E731
            return euler_integrate(expert, *map(copy, (noise, kv, prefix_mask, state)), num_steps,
                                   clean_estimates=clean_estimates, guidance=tuple(map(copy, guidance)))
    clean_estimates = check_int("clean_estimates", clean_estimates, minimum=0)
    if clean_estimates > num_steps:
        raise ValueError(f"clean_estimates must be in [0, num_steps={num_steps}], got {clean_estimates}.")
    batch, samples = noise.shape[:2]
    dt = -1.0 / num_steps
    taus = flow_times(num_steps, noise.device, noise.dtype)
    conds = expert.time_conditioning(taus)
    context = expert.context(kv, prefix_mask, state, samples)
    x = noise.flatten(0, 1)
    first = num_steps - clean_estimates
    estimates = []
    if guidance is not None:
        target, weights, max_guidance_weight = guidance
        if not bool((weights != 0).any()):
            guidance = None  # nothing to inpaint (e.g. every env starts an episode): the plain loop
        else:
            # one target per env, for each of its K samples (x is [B * K, H, A], batch-major)
            target = target.unsqueeze(1).expand(batch, samples, *target.shape[1:]).flatten(0, 1).to(x)
            weights = weights.unsqueeze(1).expand(batch, samples, weights.shape[-1]).flatten(0, 1).to(x)
    for n, cond in enumerate(conds.unbind(0)):
        if guidance is None:
            v = expert.velocity(x, cond, context, taus[n])
            model_v = v
        else:
            v, model_v = guided_velocity(lambda y, c=cond, t=taus[n]: expert.velocity(y, c, context, t), x, taus[n], target, weights,
                                         max_guidance_weight)
        if n >= first:
            estimates.append(x - taus[n] * model_v)
        x = torch.add(x, v, alpha=dt)
    x = x.unflatten(0, (batch, samples))
    if not clean_estimates:
        return x
    return x, torch.stack(estimates, dim=1).unflatten(0, (batch, samples))


class FlowMatchingSampler(TensorDictModuleBase):
    """Sample K chunks per env from one prefix KV cache, in one batch.

    Draws ``z1 ~ N(0, I)`` and ``z_k = z1 + eps * eta_k`` (k = 2..K), integrates all K through the
    same velocity field, and writes ``("vla_action", "samples")`` ``[*B, K, H, A]`` (normalized
    action space), the noise ``("vla_action", "noise")`` and sample 0 at ``("vla_action",
    "chunk")``. A noise given at ``("vla_action", "noise_in")`` is integrated instead of a fresh
    one, so the same noise and context give the same chunk bit for bit. The one Euler loop of
    the project.

    With :meth:`set_clean_estimates` on (what :class:`~tdhd_rl.transforms.DenoisingSpreadGate`
    asks for), it also writes the clean-action estimates of the last two Euler steps at
    ``("vla_action", "clean_estimates")`` ``[*B, K, 2, H, A]``; the samples do not change.

    With :meth:`set_inpainting_guidance` on (real-time chunking,
    :class:`~tdhd_rl.transforms.RealTimeChunking`), it reads the guidance target
    ``("rtc", "target")`` ``[*B, H, A]`` and the soft mask ``("rtc", "weights")`` ``[*B, H]`` and
    guides every Euler step towards the target (:func:`euler_integrate`); an env whose weights are
    all zero (no previous chunk) gets exactly zero guidance. Off (the default), nothing is read
    and the chunks are the unguided ones bit for bit.
    """

    #: Euler steps whose clean estimates are written when they are asked for (step n-1 and n)
    NUM_CLEAN_ESTIMATES = 2

    def __init__(self, expert: ActionExpert, *, num_samples: int, eps: float, num_steps: int, generator: torch.Generator | None = None):
        super().__init__()
        if num_samples < 1:
            raise ValueError(f"num_samples must be >= 1, got {num_samples}.")
        self.expert = expert
        self.num_samples, self.eps, self.num_steps = num_samples, float(eps), num_steps
        self.generator = generator
        self.clean_estimates = False
        #: the guidance's clipping weight beta, None: no inpainting guidance
        self.max_guidance_weight: float | None = None
        self.in_keys = list(self.CONTEXT_KEYS)
        self.out_keys = [keys.SAMPLES, keys.NOISE, keys.CHUNK]

    #: what the sampler always reads (the encoder's output)
    CONTEXT_KEYS = (keys.KV_CACHE, keys.PREFIX_MASK, keys.NORM_STATE)
    #: what the sampler reads when inpainting guidance is on
    GUIDANCE_KEYS = (keys.RTC_TARGET, keys.RTC_WEIGHTS)

    def set_inpainting_guidance(self, max_guidance_weight: float | None) -> FlowMatchingSampler:
        """Guide every Euler step towards ``("rtc", "target")`` under the soft mask ``("rtc",
        "weights")`` with the paper's weight clipped at ``max_guidance_weight`` (beta; RTC's
        default is 5), or stop (None); returns self."""
        if max_guidance_weight is not None:
            if isinstance(max_guidance_weight, bool) or not isinstance(max_guidance_weight, (int, float)):
                raise TypeError(f"max_guidance_weight must be a number or None, got {max_guidance_weight!r}.")
            if not (max_guidance_weight >= 0 and max_guidance_weight < float("inf")):
                raise ValueError(f"max_guidance_weight must be finite and >= 0, got {max_guidance_weight!r}.")
            max_guidance_weight = float(max_guidance_weight)
        self.max_guidance_weight = max_guidance_weight
        self.in_keys = list(self.CONTEXT_KEYS) + (list(self.GUIDANCE_KEYS) if max_guidance_weight is not None else [])
        return self

    def _guidance(self, tensordict: TensorDictBase, batch: int):
        if self.max_guidance_weight is None:
            return None
        missing = [k for k in self.GUIDANCE_KEYS if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(
                f"{type(self).__name__} has inpainting guidance on (real-time chunking) but found no {missing} in its "
                f"input: put a RealTimeChunking transform in the env stack (execution_stack(..., rtc=...)) or turn it "
                f"off with set_inpainting_guidance(None); available keys: {list(tensordict.keys(True, True))}."
            )
        target = tensordict.get(keys.RTC_TARGET)
        weights = tensordict.get(keys.RTC_WEIGHTS)
        return target.reshape(batch, *target.shape[-2:]), weights.reshape(batch, weights.shape[-1]), self.max_guidance_weight

    def set_clean_estimates(self, enabled: bool) -> FlowMatchingSampler:
        """Write ``("vla_action", "clean_estimates")`` from now on (or stop); returns self. Needs
        ``num_steps >= 2``: one Euler step has one estimate, nothing to compare it with."""
        enabled = bool(enabled)
        if enabled and self.num_steps < self.NUM_CLEAN_ESTIMATES:
            raise ValueError(
                f"clean estimates of the last {self.NUM_CLEAN_ESTIMATES} Euler steps need num_steps >= "
                f"{self.NUM_CLEAN_ESTIMATES}, but the sampler integrates num_steps={self.num_steps}."
            )
        self.clean_estimates = enabled
        self.out_keys = [keys.SAMPLES, keys.NOISE, keys.CHUNK, *([keys.CLEAN_ESTIMATES] if enabled else [])]
        return self

    def __getstate__(self):
        # torch.multiprocessing's shared-memory pickling does not carry a torch.Generator into a
        # spawned process (collector workers): carry its state as bytes and rebuild it there
        state = super().__getstate__() if hasattr(super(), "__getstate__") else self.__dict__
        state = dict(state)
        generator = state.pop("generator", None)
        state["_generator_state"] = None if generator is None else generator.get_state().numpy().tobytes()
        return state

    def __setstate__(self, state):
        state = dict(state)
        generator_state = state.pop("_generator_state", None)
        super().__setstate__(state)
        self.generator = None
        if generator_state is not None:
            self.generator = torch.Generator()
            self.generator.set_state(torch.frombuffer(bytearray(generator_state), dtype=torch.uint8))

    def integrate(self, noise, kv, prefix_mask, state, *, clean_estimates: int = 0, guidance=None):
        """The K chunks ``[B, K, H, A]`` from their noises (and the clean estimates of the last
        ``clean_estimates`` steps): the Euler loop (:func:`euler_integrate`). A sampler of another
        family (:class:`~tdhd_rl.modules.diffusion.DDIMSampler`) replaces this one method."""
        return euler_integrate(self.expert, noise, kv, prefix_mask, state, self.num_steps,
                               clean_estimates=clean_estimates, guidance=guidance)

    def draw_noise(self, batch: int, device, dtype=torch.float32) -> torch.Tensor:
        """``z1 ~ N(0, I)`` and ``z_k = z1 + eps * eta_k`` for k = 2..K: ``[batch, K, H, A]``."""
        cfg = self.expert.config
        shape = (batch, 1, cfg.horizon, cfg.action_dim)
        z1 = torch.randn(shape, generator=self.generator, dtype=dtype).to(device)
        if self.num_samples == 1:
            return z1
        eta = torch.randn((batch, self.num_samples - 1, *shape[2:]), generator=self.generator, dtype=dtype).to(device)
        return torch.cat([z1, z1 + self.eps * eta], dim=1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict.batch_size
        kv = tensordict.get(keys.KV_CACHE)
        kv = kv.reshape(-1, *kv.shape[-5:])
        mask = tensordict.get(keys.PREFIX_MASK).reshape(kv.shape[0], -1)
        state = tensordict.get(keys.NORM_STATE).reshape(kv.shape[0], -1)
        noise = tensordict.get(keys.NOISE_IN, None)
        if noise is None:
            noise = self.draw_noise(kv.shape[0], kv.device, kv.dtype)
        else:
            noise = noise.reshape(kv.shape[0], *noise.shape[-3:])
        guidance = self._guidance(tensordict, kv.shape[0])
        if self.clean_estimates:
            samples, estimates = self.integrate(noise, kv, mask, state, clean_estimates=self.NUM_CLEAN_ESTIMATES,
                                                guidance=guidance)
            tensordict.set(keys.CLEAN_ESTIMATES, estimates.reshape(*batch_shape, *estimates.shape[1:]))
        else:
            samples = self.integrate(noise, kv, mask, state, guidance=guidance)
        samples = samples.reshape(*batch_shape, *samples.shape[1:])
        tensordict.set(keys.SAMPLES, samples)
        tensordict.set(keys.NOISE, noise.reshape(*batch_shape, *noise.shape[1:]))
        tensordict.set(keys.CHUNK, samples[..., 0, :, :])
        return tensordict
