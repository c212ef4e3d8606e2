"""Sample prediction (PolicyConfig.prediction = "sample"): the head predicts the clean chunk, the
velocity is the straight path's, the loss compares the chunk, the Euler loop is unchanged."""
import pytest
import torch

from tdhd_rl import keys
from tdhd_rl.modules import FlowMatchingLoss, PolicyConfig, compute_stats, euler_integrate, load_policy, make_policy, save_policy
from tdhd_rl.modules.sampler import flow_times
from tests.test_policy import TINY, TOKENIZER, fit, observations
from tests.test_sampler import perturbed_expert, random_expert_inputs


def sample_expert(variant, seed=0):
    expert = perturbed_expert(variant, seed=seed)
    expert.config.prediction = "sample"  # the same weights, read as a clean-chunk head
    return expert


def test_a_bad_prediction_is_named():
    with pytest.raises(ValueError, match=r"prediction must be one of \('velocity', 'sample'\), got 'noise'"):
        PolicyConfig(prediction="noise")


@pytest.mark.parametrize("variant", ["pi0", "pi05"])
def test_the_velocity_is_the_straight_path_to_the_predicted_chunk(variant):
    expert = sample_expert(variant)
    x, kv, mask, state = random_expert_inputs(expert, batch=3, samples=2)
    tau = torch.tensor([[0.9, 0.3], [0.5, 0.5], [0.05, 1.0]])
    with torch.no_grad():
        head = expert(x, tau, kv, mask, state, head=True)
        v = expert(x, tau, kv, mask, state)
        velocity_head = perturbed_expert(variant)(x, tau, kv, mask, state)  # the same weights as a velocity head
    torch.testing.assert_close(head, velocity_head)  # the head is the network either way
    torch.testing.assert_close(v, (x - head) / tau[..., None, None])
    # the clean estimate the TDHD / RTC code reads off a velocity is the head's chunk
    torch.testing.assert_close(x - tau[..., None, None] * v, head, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("variant", ["pi0", "pi05"])
def test_the_euler_loop_ends_at_the_last_predicted_chunk(variant):
    # the last Euler step goes from tau = 1/N to 0 along (x - A_hat) / tau: it lands on A_hat
    expert = sample_expert(variant, seed=1)
    noise, kv, mask, state = random_expert_inputs(expert, batch=2, samples=3, seed=1)
    with torch.no_grad():
        actions, estimates = euler_integrate(expert, noise, kv, mask, state, num_steps=5, clean_estimates=2)
        manual = noise
        for tau in flow_times(5):
            v = expert(manual, tau.expand(2, 3), kv, mask, state)
            manual = manual - v / 5
    # (x - A_hat) / tau scales the rounding of the two code paths by up to 1 / tau = 5
    torch.testing.assert_close(actions, manual, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(actions, estimates[:, :, -1], rtol=1e-4, atol=1e-4)


def test_the_loss_compares_the_predicted_chunk_with_the_target():
    policy = make_policy({**TINY, "variant": "pi0", "prediction": "sample"}, tokenizer=TOKENIZER, seed=0)
    batch = observations(4)
    batch[keys.CHUNK] = torch.randn(4, 8, 14)
    loss = FlowMatchingLoss(policy, generator=torch.Generator().manual_seed(3))(batch.clone())["loss"]
    # the same draws by hand: noise, then the flow time (Beta(1.5, 1) by its inverse CDF)
    g = torch.Generator().manual_seed(3)
    td = policy.encoder(batch.select(*policy.encoder.in_keys, strict=False).copy())
    target = policy.action_normalizer.normalize(batch[keys.CHUNK]).unsqueeze(1)
    noise = torch.randn(target.shape, generator=g)
    tau = torch.rand(4, 1, generator=g) ** (1 / 1.5) * 0.999 + 0.001
    x_tau = tau[..., None, None] * noise + (1 - tau[..., None, None]) * target
    head = policy.sampler.expert(x_tau, tau, td[keys.KV_CACHE], td[keys.PREFIX_MASK], td[keys.NORM_STATE], head=True)
    torch.testing.assert_close(loss, (head - target).pow(2).mean())


def test_sample_prediction_fits_a_deterministic_map_more_precisely():
    # chunks that are a fixed function of the state: after the same training, the chunks the
    # sample-predicting policy samples are closer to the targets than the velocity policy's
    torch.manual_seed(0)
    data = observations(64, seed=1)
    w = torch.randn(28, 14) * 0.3
    data[keys.CHUNK] = torch.tanh(data[keys.STATE] @ w).unsqueeze(1) * (1 + torch.linspace(0, 1, 8).view(1, 8, 1))
    errors = {}
    for prediction in ("velocity", "sample"):
        policy = make_policy({**TINY, "variant": "pi0", "prediction": prediction, "num_samples": 1},
                             action_stats=compute_stats(data[keys.CHUNK]), state_stats=compute_stats(data[keys.STATE]),
                             tokenizer=TOKENIZER, seed=0)
        fit(policy, data, 250)
        with torch.no_grad():
            out = policy.unnormalizer(chunk_key=keys.SAMPLES)(policy(data.exclude(keys.CHUNK).clone()))
        errors[prediction] = (out[keys.SAMPLES][:, 0] - data[keys.CHUNK]).abs().mean().item()
    print(errors)
    assert errors["sample"] < 0.7 * errors["velocity"], errors


def test_the_checkpoint_keeps_the_prediction(tmp_path):
    policy = make_policy({**TINY, "prediction": "sample"}, tokenizer=TOKENIZER, seed=0)
    restored = load_policy(save_policy(policy, tmp_path / "p.pt"))
    assert restored.config.prediction == "sample"
    obs = observations()
    obs[keys.NOISE_IN] = torch.randn(3, 2, 8, 14)
    assert torch.equal(restored(obs.clone())[keys.SAMPLES], policy(obs.clone())[keys.SAMPLES])
