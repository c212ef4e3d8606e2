"""The diffusion baselines (RDT-style, Octo-style): DDPM training, deterministic DDIM sampling of
K nearby noises from one prefix, the same keys, checkpoints and strategies as the flow family."""
from pathlib import Path

import pytest
import torch

from tdhd_rl import keys
from tdhd_rl.modules import PolicyConfig, load_policy, make_loss, make_policy, save_policy
from tdhd_rl.modules.diffusion import DDIMSampler, DiffusionLoss, OctoHead, ddim_integrate, make_schedulers
from tdhd_rl.modules.action_expert import ActionExpert
from tests.test_observation_policy import CONF, config, observations
from tests.test_policy import TOKENIZER, fit

H = 12
FAMILIES = [("rdt", "pi05"), ("octo", "pi0"), ("octo", "pi05")]


def policy(family, variant, mode="state", seed=0, horizon=H, **overrides):
    return make_policy(config(mode, variant=variant, horizon=horizon, family=family, num_steps=5, **overrides),
                       tokenizer=TOKENIZER, seed=seed).eval()


def test_config_names_the_family_and_its_schedule():
    with pytest.raises(ValueError, match=r"family must be one of \('flow', 'rdt', 'octo'\), got 'ddpm'"):
        PolicyConfig(family="ddpm")
    with pytest.raises(ValueError, match="prediction='sample' is the flow family's head"):
        PolicyConfig(family="rdt", prediction="sample")
    with pytest.raises(ValueError, match="num_steps=20 DDIM steps need at least as many DDPM timesteps"):
        PolicyConfig(family="octo", num_steps=20, diffusion_timesteps=10)
    with pytest.raises(ValueError, match="beta_schedule must be one of"):
        PolicyConfig(family="rdt", beta_schedule="cosine")
    assert not PolicyConfig().diffusion and PolicyConfig(family="octo").diffusion


@pytest.mark.parametrize("family, variant", FAMILIES)
def test_the_family_builds_its_denoiser_sampler_and_loss(family, variant):
    p = policy(family, variant)
    assert isinstance(p.sampler, DDIMSampler)
    assert isinstance(p.sampler.expert, ActionExpert if family == "rdt" else OctoHead)
    assert isinstance(make_loss(p), DiffusionLoss)
    with pytest.raises(ValueError, match="inpainting guidance steers the flow's velocity"):
        p.set_inpainting_guidance(5.0)


def manual_ddim(denoiser, scheduler, noise, kv, mask, state):
    """DDIM with eta = 0 written out (Song et al. 2021, eq. 12): the reference for diffusers' step."""
    batch, k = noise.shape[:2]
    abar = scheduler.alphas_cumprod.to(noise.dtype)
    t_all = scheduler.timesteps
    context = denoiser.context(kv, mask, state, k)
    x = noise.flatten(0, 1)
    step = scheduler.config.num_train_timesteps // scheduler.num_inference_steps
    for t in t_all:
        cond = denoiser.time_conditioning((t.to(noise.dtype) / scheduler.config.num_train_timesteps).reshape(1))[0]
        eps = denoiser.head(x, cond, context)
        prev = int(t) - step
        a_t, a_prev = abar[int(t)], (abar[prev] if prev >= 0 else torch.tensor(1.0))
        x0 = (x - (1 - a_t).sqrt() * eps) / a_t.sqrt()
        x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
    return x.unflatten(0, (batch, k))


@pytest.mark.parametrize("family, variant", FAMILIES)
def test_ddim_is_the_deterministic_update_and_k_noises_share_one_prefix(family, variant):
    p = policy(family, variant)
    td = p.encoder(observations("state", batch=3))
    kv, mask, state = td[keys.KV_CACHE], td[keys.PREFIX_MASK], td[keys.NORM_STATE]
    noise = p.sampler.draw_noise(3, kv.device)
    assert noise.shape == (3, 2, H, 14)
    with torch.no_grad():
        ours = ddim_integrate(p.sampler.expert, p.sampler.scheduler, noise, kv, mask, state)
        reference = manual_ddim(p.sampler.expert, p.sampler.scheduler, noise, kv, mask, state)
        torch.testing.assert_close(ours, reference, rtol=1e-4, atol=1e-5)
        # deterministic: the same noise gives the same chunk, bit for bit; each sample of the batch of
        # K is the one it would be alone (the K trajectories only share the prefix)
        again = ddim_integrate(p.sampler.expert, p.sampler.scheduler, noise, kv, mask, state)
        assert torch.equal(ours, again)
        alone = ddim_integrate(p.sampler.expert, p.sampler.scheduler, noise[:, 1:], kv, mask, state)
        torch.testing.assert_close(ours[:, 1:], alone, rtol=1e-5, atol=1e-6)
        # clean estimates: DDIM's predicted clean chunks of the last two steps, the chunks unchanged
        same, estimates = ddim_integrate(p.sampler.expert, p.sampler.scheduler, noise, kv, mask, state, clean_estimates=2)
        assert torch.equal(same, ours) and estimates.shape == (3, 2, 2, H, 14)
        torch.testing.assert_close(estimates[:, :, -1], ours, rtol=1e-4, atol=1e-5)  # the last step lands on its x0


@pytest.mark.parametrize("family, variant", FAMILIES)
def test_the_policy_writes_the_flow_familys_keys_and_round_trips(family, variant, tmp_path):
    p = policy(family, variant)
    obs = observations("state", batch=2)
    with torch.no_grad():
        out = p(obs.clone())
    assert out[keys.SAMPLES].shape == (2, 2, H, 14) and torch.equal(out[keys.CHUNK], out[keys.SAMPLES][:, 0])
    assert keys.KV_CACHE not in out.keys(True)
    # nearby noises: z2 = z1 + eps * eta
    noise = out[keys.NOISE]
    assert (noise[:, 1] - noise[:, 0]).abs().max() < 1.0
    q = load_policy(save_policy(p, tmp_path / "policy.pt")).eval()
    assert q.config.family == family and isinstance(q.sampler, DDIMSampler)
    with torch.no_grad():
        again = q(obs.clone().set(keys.NOISE_IN, noise))
    torch.testing.assert_close(again[keys.SAMPLES], out[keys.SAMPLES])
    # collector workers receive the policy pickled: the scheduler and the generator travel with it
    import pickle

    r = pickle.loads(pickle.dumps(p))
    with torch.no_grad():
        torch.testing.assert_close(r(obs.clone().set(keys.NOISE_IN, noise))[keys.SAMPLES], out[keys.SAMPLES])


@pytest.mark.slow
@pytest.mark.parametrize("family, variant, batch_size, lr, steps", [("rdt", "pi05", 8, 1e-2, 400), ("octo", "pi0", 64, 1e-3, 300)])
def test_ddpm_training_then_ddim_recovers_a_chunk(family, variant, batch_size, lr, steps):
    """Trained on one observation and one target chunk, the noise prediction is learnt and DDIM
    from fresh noises lands near the chunk (Octo's MLP head over the whole chunk needs more
    samples per step and a smaller step than the per-token transformer)."""
    torch.manual_seed(0)
    p = policy(family, variant, mode="state", num_samples=1).train()
    obs = observations("state", batch=batch_size, seed=1)
    target = torch.linspace(-0.8, 0.8, H)[None, :, None].expand(batch_size, H, 14).clone()
    batch = obs.clone().set(keys.CHUNK, target)
    with torch.no_grad():
        before = (p.eval()(obs[:8].clone())[keys.CHUNK] - target[:8]).abs().mean().item()
    _, final = fit(p.train(), batch, steps, lr=lr)  # the noise-prediction loss, ~1 untrained (E[z^2])
    with torch.no_grad():
        after = (p.eval()(obs[:8].clone())[keys.CHUNK] - target[:8]).abs().mean().item()
    assert final < 0.15 and after < 0.2 * before, (final, before, after)


def test_diffusion_schedulers_share_the_training_betas():
    cfg = PolicyConfig(family="rdt", num_steps=10, diffusion_timesteps=100)
    ddpm, ddim = make_schedulers(cfg)
    torch.testing.assert_close(ddpm.alphas_cumprod, ddim.alphas_cumprod)
    assert ddim.timesteps.tolist() == list(range(90, -1, -10))


@pytest.mark.parametrize("strategy", ["tdhd", "agreement", "denoising_spread", "temporal_ensemble"])
def test_every_strategy_evaluates_a_diffusion_checkpoint(tmp_path, strategy):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    import tdhd_rl.evaluate

    path = save_policy(policy("octo", "pi0", horizon=25), tmp_path / "octo.pt")  # the strategies' s_max
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(config_name="evaluate", overrides=[
            f"checkpoint={path}", f"strategy={strategy}", "env=needle_reach", "env.max_steps=12", "episodes=1",
            "num_envs=1", "chunks_per_batch=2", "threads=1", f"out_dir={tmp_path / 'eval'}"])
    metrics = tdhd_rl.evaluate.evaluate(OmegaConf.to_container(cfg, resolve=False))
    assert metrics["episodes"] == 1 and metrics["observation"] == "state"
    assert metrics["policy"] == "octo"  # Table I's row name: the family, not the prefix's variant (pi0)


@pytest.mark.parametrize("family, variant, method", [("flow", "pi0", "pi0"), ("flow", "pi05", "pi05"),
                                                     ("rdt", "pi05", "rdt"), ("octo", "pi0", "octo")])
def test_the_method_name_is_the_variant_or_the_diffusion_family(family, variant, method):
    assert PolicyConfig(family=family, variant=variant).method == method


def family_fields() -> set[str]:
    """The fields the families' configs add to a base recipe (conf/policy/diffusion/<family>.yaml)."""
    from omegaconf import OmegaConf

    return {k for path in (Path(CONF) / "policy" / "diffusion").glob("*.yaml") for k in OmegaConf.load(path)}


@pytest.mark.parametrize("name, base", [("rdt", "pi05"), ("octo", "pi0"), ("rdt_object", "pi05_object"),
                                        ("octo_object", "pi0_object"), ("rdt_object_staged", "pi05_object_staged"),
                                        ("octo_object_staged", "pi0_object_staged")])
def test_a_baseline_config_is_its_base_recipe_and_the_family_fields(name, base):
    """The baselines are trained on the recipe they are compared with: composing one changes
    nothing of its base's model (width, depth, horizon, normalization, observation...) but the
    family's own fields (the state baselines once took the image model's width 256 / depth 4)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        baseline, recipe = (compose(config_name="train", overrides=[f"policy={n}", "out_dir=/tmp/unused"]).policy
                            for n in (name, base))
    changed = {k for k in set(baseline) | set(recipe) if baseline.get(k) != recipe.get(k)}
    fields = family_fields()
    assert "family" in fields and changed and changed <= fields, sorted(changed - fields)


@pytest.mark.parametrize("name, family, mode", [("rdt", "rdt", "image"), ("octo", "octo", "image"),
                                                ("rdt_object", "rdt", "state"), ("octo_object", "octo", "state")])
def test_the_baseline_configs_compose_with_train(name, family, mode):
    from hydra import compose, initialize_config_dir

    from tdhd_rl.config_schema import TrainConfig, checked

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(config_name="train", overrides=[f"policy={name}", "out_dir=/tmp/unused"])
    policy_cfg = checked(TrainConfig, cfg)["policy"]
    assert policy_cfg["family"] == family and policy_cfg.get("observation", "image") == mode
    assert policy_cfg["variant"] == ("pi05" if family == "rdt" else "pi0")
    if mode == "state":
        assert policy_cfg["delta_reference"] == "object"
        policy_cfg = {**policy_cfg, "tracked_dim": 9, "delta_state_dims": [0, 1, 2, 0, 1, 2]}
    p = make_policy(policy_cfg, tokenizer=TOKENIZER, seed=0)
    assert isinstance(p.sampler, DDIMSampler) and p.sampler.scheduler.timesteps.numel() == 10
