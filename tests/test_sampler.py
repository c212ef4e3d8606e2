"""The Euler sampler against a step-by-step reference of the same math.

The sampler computes the flow-time conditioning for all steps before the loop and lays the
prefix out once per chunk; the reference below recomputes everything inside every step, each
operation written out as the model defines it (time MLP and adaptive norms per step, masked_fill
of the padded prefix, one softmax over [prefix, suffix] scores).
"""
from pathlib import Path

import pytest
import torch

from tdhd_rl import keys
from tdhd_rl.envs import make_env
from tdhd_rl.modules import euler_integrate, load_policy, make_policy
from tdhd_rl.modules.layers import AdaRMSNorm, time_embedding
from tdhd_rl.modules.sampler import flow_times
from tdhd_rl.testing import tiny_policy_config
from tests.test_policy import TOKENIZER

CHECKPOINTS = sorted((Path(__file__).resolve().parents[1] / "checkpoints").glob("*.pt"))


def reference_norm(norm, x, cond):
    normed = x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + 1e-6)
    if not isinstance(norm, AdaRMSNorm):
        return normed * norm.weight
    scale, shift = norm.to_scale_shift(cond).unsqueeze(-2).chunk(2, dim=-1)
    return normed * (1 + scale) + shift


def reference_layer(layer, y, prefix_k, prefix_v, prefix_mask, cond):
    """``y`` ``[B, K, T, D]``; the prefix ``[B, heads, T_p, d]`` shared by the K samples."""
    B, K, T, _ = y.shape
    H, scale = layer.heads, layer.scale
    q, k, v = (t.unflatten(-1, (H, -1)).permute(0, 3, 1, 2, 4) for t in layer.qkv(reference_norm(layer.norm1, y, cond)).chunk(3, dim=-1))
    n_p = prefix_k.shape[-2]
    scores_p = (q.reshape(B, H, K * T, -1) @ prefix_k.transpose(-1, -2)).view(B, H, K, T, n_p) * scale
    scores_p = scores_p.masked_fill(~prefix_mask[:, None, None, None, :], float("-inf"))
    scores_s = (q @ k.transpose(-1, -2)) * scale
    weights = torch.softmax(torch.cat([scores_p, scores_s], dim=-1), dim=-1)
    attn = (weights[..., :n_p].reshape(B, H, K * T, n_p) @ prefix_v).view(B, H, K, T, -1)
    attn = attn + weights[..., n_p:] @ v
    y = y + layer.out(attn.permute(0, 2, 3, 1, 4).flatten(-2))
    return y + layer.mlp(reference_norm(layer.norm2, y, cond))


def reference_velocity(expert, x, tau, kv, prefix_mask, state):
    """``x`` ``[B, K, H, A]``, ``tau`` ``[B, K]``: everything recomputed from ``tau`` (the
    velocity, from the clean-chunk head with ``prediction = "sample"``)."""
    cfg = expert.config
    temb = time_embedding(tau, cfg.expert_width)
    tokens = expert.action_in(x) + expert.pos
    cond = None
    if cfg.variant == "pi0":
        t = temb.unsqueeze(-2).expand(*tokens.shape[:-1], temb.shape[-1])
        tokens = expert.time_mlp(torch.cat([tokens, t], dim=-1))
        s = expert.state_in(state).unsqueeze(1).unsqueeze(2).expand(-1, x.shape[1], 1, -1)
        tokens = torch.cat([s, tokens], dim=-2)
    else:
        cond = expert.time_mlp(temb)
    for layer, layer_kv in zip(expert.layers, kv.unbind(1)):
        tokens = reference_layer(layer, tokens, layer_kv[:, 0], layer_kv[:, 1], prefix_mask, cond)
    out = expert.action_out(reference_norm(expert.norm, tokens[..., -cfg.horizon:, :], None))
    if cfg.prediction == "sample":  # the head is the clean chunk: the straight path's velocity
        return (x - out) / tau[..., None, None]
    return out


def reference_euler(expert, noise, kv, prefix_mask, state, num_steps):
    x, dt = noise, -1.0 / num_steps
    tau = torch.ones(noise.shape[:2], dtype=noise.dtype)
    for _ in range(num_steps):
        x = x + dt * reference_velocity(expert, x, tau, kv, prefix_mask, state)
        tau = tau + dt
    return x


def random_expert_inputs(expert, batch, samples, seed=0):
    """A random prefix cache with padded tokens in every row, a state and a noise."""
    cfg, g = expert.config, torch.Generator().manual_seed(seed)
    n_p = 20
    kv = torch.randn(batch, cfg.depth, 2, cfg.heads, n_p, cfg.head_dim, generator=g)
    mask = torch.rand(batch, n_p, generator=g) > 0.3
    mask[:, 0] = True
    state = torch.randn(batch, cfg.state_dim, generator=g)
    noise = torch.randn(batch, samples, cfg.horizon, cfg.action_dim, generator=g)
    return noise, kv, mask, state


def perturbed_expert(variant, seed=0, prediction="velocity"):
    """The expert of a tiny policy with every weight redrawn: the default init keeps the
    adaptive norms near identity, which would hide a wrong time path."""
    expert = make_policy(tiny_policy_config(variant=variant, prediction=prediction), tokenizer=TOKENIZER,
                         seed=seed).sampler.expert
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in expert.named_parameters():
            is_norm_gain = name.endswith("norm.weight") or name.endswith(("norm1.weight", "norm2.weight"))
            p.copy_(torch.randn(p.shape, generator=g) * 0.3 + (1.0 if is_norm_gain else 0.0))
    return expert


@pytest.mark.parametrize("prediction", ["velocity", "sample"])
@pytest.mark.parametrize("variant", ["pi0", "pi05"])
@pytest.mark.parametrize("batch,samples", [(1, 1), (1, 2), (3, 2), (2, 3)])
def test_euler_loop_matches_the_step_by_step_reference(variant, batch, samples, prediction):
    expert = perturbed_expert(variant, prediction=prediction)
    noise, kv, mask, state = random_expert_inputs(expert, batch, samples)
    with torch.no_grad():
        fast = euler_integrate(expert, noise, kv, mask, state, num_steps=10)
        ref = reference_euler(expert, noise, kv, mask, state, num_steps=10)
    assert fast.shape == noise.shape
    torch.testing.assert_close(fast, ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("prediction", ["velocity", "sample"])
@pytest.mark.parametrize("variant", ["pi0", "pi05"])
def test_expert_forward_matches_the_reference_per_sample_times(variant, prediction):
    """The training path: one call with a different flow time per trajectory."""
    expert = perturbed_expert(variant, seed=1, prediction=prediction)
    x, kv, mask, state = random_expert_inputs(expert, batch=4, samples=2, seed=1)
    tau = torch.rand(4, 2, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        torch.testing.assert_close(expert(x, tau, kv, mask, state), reference_velocity(expert, x, tau, kv, mask, state), rtol=1e-5, atol=1e-5)
    # one time per env, broadcast over its samples (FlowMatchingLoss passes [B, 1] with K = 1)
    with torch.no_grad():
        torch.testing.assert_close(expert(x[:, :1], tau[:, :1], kv, mask, state), reference_velocity(expert, x[:, :1], tau[:, :1], kv, mask, state), rtol=1e-5, atol=1e-5)


def test_flow_times_are_the_accumulated_schedule():
    tau, expected = torch.ones(()), []
    for _ in range(10):
        expected.append(tau)
        tau = tau + (-1.0 / 10)
    assert torch.equal(flow_times(10), torch.stack(expected))


@pytest.mark.parametrize("path", CHECKPOINTS, ids=lambda p: p.stem)
def test_shipped_checkpoints_sample_the_reference_chunks(path):
    policy = load_policy(path).eval()
    env = make_env("tissue" if "tissue" in path.stem else "needle", observation=policy.observation,
                   image_size=policy.config.image_size, seed=0)
    obs = env.reset()
    env.close()
    policy.set_num_samples(2)
    with torch.no_grad():
        out = policy(obs.clone())
        ctx = policy.encoder(obs.clone())
        kv = ctx.get(keys.KV_CACHE).unsqueeze(0)
        args = (out[keys.NOISE].unsqueeze(0), kv, ctx.get(keys.PREFIX_MASK).unsqueeze(0), ctx.get(keys.NORM_STATE).unsqueeze(0))
        if policy.config.diffusion:  # the diffusion baselines: DDIM written out
            from tests.test_diffusion import manual_ddim

            ref = manual_ddim(policy.sampler.expert, policy.sampler.scheduler, *args)
        else:
            ref = reference_euler(policy.sampler.expert, *args, policy.config.num_steps)
    tol = 1e-4 if policy.config.diffusion else 1e-5  # diffusers' DDIM step against eq. 12 written out
    torch.testing.assert_close(out[keys.SAMPLES], ref[0], rtol=tol, atol=1e-5)
