"""The flow-matching VLA policy: shapes, determinism, the shared prefix, learning, checkpoints."""
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from tensordict import NonTensorStack, TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import Compose, TransformedEnv

from tdhd_rl import keys
from tdhd_rl.envs import make_env
from tdhd_rl.envs.tasks import instructions
from tdhd_rl.language import InstructionTokenizer
from tdhd_rl.modules import FlowMatchingLoss, PolicyConfig, compute_stats, load_policy, make_loss, make_policy, save_policy
from tdhd_rl.testing import tiny_policy_config
from tdhd_rl.transforms import ChunkExecutor, TDHDTransform

CONF = str(Path(__file__).resolve().parents[1] / "conf")
STEPS = 250
#: the tiny policy of these tests (test_delta_actions imports it)
TINY = tiny_policy_config(variant="pi05", num_steps=4, tokens_per_view=16)
INSTRUCTION = "move the left instrument to the needle midpoint"
#: the tokenizer of the task suites' instructions (a policy takes its tokenizer: make_policy)
TOKENIZER = InstructionTokenizer(instructions())


def observations(batch=3, size=(16, 16), seed=0):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {keys.camera_key(c): torch.randint(0, 256, (batch, 3, *size), generator=g, dtype=torch.uint8) for c in keys.CAMERAS},
        batch_size=[batch],
    )
    td[keys.STATE] = torch.rand(batch, 28, generator=g) * 2 - 1
    td[keys.INSTRUCTION] = NonTensorStack(*[INSTRUCTION] * batch)
    return td


@pytest.mark.parametrize("variant", ["pi0", "pi05"])
@pytest.mark.parametrize("num_samples", [1, 2, 3])
def test_shapes_and_dtypes(variant, num_samples):
    policy = make_policy({**TINY, "variant": variant, "num_samples": num_samples}, tokenizer=TOKENIZER, seed=0)
    out = policy(observations())
    assert out[keys.SAMPLES].shape == (3, num_samples, 8, 14) and out[keys.SAMPLES].dtype == torch.float32
    assert out[keys.NOISE].shape == (3, num_samples, 8, 14)
    assert torch.equal(out[keys.CHUNK], out[keys.SAMPLES][:, 0])
    assert bool(torch.isfinite(out[keys.SAMPLES]).all())


def test_unbatched_observation():
    policy = make_policy(TINY, tokenizer=TOKENIZER, seed=0)
    out = policy(observations(1)[0])
    assert out[keys.SAMPLES].shape == (2, 8, 14)


@pytest.mark.parametrize("variant", ["pi0", "pi05"])
def test_deterministic_given_the_noise(variant):
    policy = make_policy({**TINY, "variant": variant}, tokenizer=TOKENIZER, seed=0)
    obs = observations()
    first = policy(obs.clone())
    again = obs.clone()
    again[keys.NOISE_IN] = first[keys.NOISE]
    assert torch.equal(policy(again)[keys.SAMPLES], first[keys.SAMPLES])  # bit for bit
    # two policies from the same seed draw the same noises
    assert torch.equal(make_policy({**TINY, "variant": variant}, tokenizer=TOKENIZER, seed=0)(obs.clone())[keys.SAMPLES], first[keys.SAMPLES])


@pytest.mark.parametrize("num_samples", [1, 2, 4])
def test_prefix_runs_once_per_chunk_whatever_k(num_samples):
    policy = make_policy({**TINY, "num_samples": num_samples}, tokenizer=TOKENIZER, seed=0)
    calls = []
    policy.encoder.register_forward_hook(lambda module, args, out: calls.append(1))
    for i in range(3):
        policy(observations())
        assert len(calls) == i + 1


def test_trajectories_differ_only_through_their_noise():
    policy = make_policy({**TINY, "num_samples": 3}, tokenizer=TOKENIZER, seed=0)
    obs = observations()
    z = torch.randn(3, 1, 8, 14).expand(3, 3, 8, 14).clone()
    same = obs.clone()
    same[keys.NOISE_IN] = z
    samples = policy(same)[keys.SAMPLES]
    torch.testing.assert_close(samples[:, 1], samples[:, 0], rtol=0, atol=1e-6)  # same noise, same chunk
    out = policy(obs.clone())
    assert not torch.allclose(out[keys.SAMPLES][:, 1], out[keys.SAMPLES][:, 0])
    # the perturbed copies stay close to z1: z_k - z1 = eps * eta
    noise = out[keys.NOISE]
    assert (noise[:, 1:] - noise[:, :1]).std().item() == pytest.approx(0.1, rel=0.2)
    # one batched pass equals K separate passes with the same noises
    single = make_policy({**TINY, "num_samples": 1}, tokenizer=TOKENIZER, seed=0)
    single.load_state_dict(policy.state_dict())
    for k in range(3):
        alone = obs.clone()
        alone[keys.NOISE_IN] = noise[:, k : k + 1]
        torch.testing.assert_close(single(alone)[keys.SAMPLES][:, 0], out[keys.SAMPLES][:, k], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("variant", ["pi0", "pi05"])
def test_gradients_reach_every_parameter(variant):
    policy = make_policy({**TINY, "variant": variant}, tokenizer=TOKENIZER, seed=0)
    batch = observations(4)
    batch[keys.CHUNK] = torch.randn(4, 8, 14)
    FlowMatchingLoss(policy)(batch)["loss"].backward()
    missing = [n for n, p in policy.named_parameters() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert missing == []


def padded_batch():
    """Two samples whose chunks end after 4 of their 8 steps."""
    batch = observations(2)
    batch[keys.CHUNK] = torch.randn(2, 8, 14)
    pad = torch.zeros(2, 8, dtype=torch.bool)
    pad[:, 4:] = True
    batch[keys.ACTION_IS_PAD] = pad
    return batch


def test_padding_is_masked():
    policy = make_policy(TINY, tokenizer=TOKENIZER, seed=0)
    batch = padded_batch()
    loss = FlowMatchingLoss(policy, generator=torch.Generator().manual_seed(0))
    a = loss(batch)["loss"]
    batch[keys.CHUNK][:, 4:] = 1e3  # garbage past the episode end must not matter
    b = FlowMatchingLoss(policy, generator=torch.Generator().manual_seed(0))(batch)["loss"]
    torch.testing.assert_close(a, b)


def test_hold_padding_trains_the_held_last_action():
    policy = make_policy(TINY, tokenizer=TOKENIZER, seed=0)
    batch = padded_batch()
    hold = FlowMatchingLoss(policy, padding="hold", generator=torch.Generator().manual_seed(0))(batch)["loss"]
    # the same as an unpadded chunk that holds its last valid action past the end
    held = batch.clone()
    held[keys.CHUNK][:, 4:] = held[keys.CHUNK][:, 3:4]
    del held[keys.ACTION_IS_PAD]
    explicit = FlowMatchingLoss(policy, generator=torch.Generator().manual_seed(0))(held)["loss"]
    torch.testing.assert_close(hold, explicit)
    masked = FlowMatchingLoss(policy, generator=torch.Generator().manual_seed(0))(batch)["loss"]
    assert not torch.isclose(hold, masked)  # the padded steps count
    with pytest.raises(ValueError, match="padding must be one of .*'clip'"):
        FlowMatchingLoss(policy, padding="clip")


def fit(policy, data, steps: int, lr: float = 2e-3) -> tuple[float, float]:
    """Adam on the family's loss (``make_loss``: flow matching, or DDPM for the diffusion
    families) of ``data`` for ``steps`` steps: the mean loss of the first 10 steps and of the last 20."""
    loss_fn = make_loss(policy, generator=torch.Generator().manual_seed(0))
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        loss = loss_fn(data)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return sum(losses[:10]) / 10, sum(losses[-20:]) / 20


@pytest.mark.parametrize("variant", ["pi0", "pi05"])
def test_overfits_a_tiny_dataset(variant):
    # 64 samples whose action chunks are a fixed function of the state: the flow-matching loss
    # can go to ~0 there, and must fall at least 10x
    torch.manual_seed(0)
    data = observations(64, seed=1)
    w = torch.randn(28, 14) * 0.3
    ramp = torch.linspace(0, 1, 8).view(1, 8, 1)
    actions = torch.tanh(data[keys.STATE] @ w).unsqueeze(1) * (1 + ramp)
    data[keys.CHUNK] = actions
    stats = compute_stats(actions)
    policy = make_policy({**TINY, "variant": variant}, action_stats=stats, state_stats=compute_stats(data[keys.STATE]), tokenizer=TOKENIZER, seed=0)
    start, end = fit(policy, data, STEPS)
    print(f"{variant}: loss {start:.3f} -> {end:.4f} ({start / end:.0f}x)")
    assert end < start / 10, (start, end)


def test_checkpoint_round_trip(tmp_path):
    policy = make_policy({**TINY, "variant": "pi0", "normalization": "zscore"},
                         action_stats=compute_stats(torch.randn(100, 14) * 3 + 1), tokenizer=TOKENIZER, seed=0)
    path = save_policy(policy, tmp_path / "ckpt" / "policy.pt")
    restored = load_policy(path)
    assert restored.config == policy.config
    assert restored.tokenizer.vocab == policy.tokenizer.vocab
    obs = observations()
    obs[keys.NOISE_IN] = torch.randn(3, 2, 8, 14)
    assert torch.equal(restored(obs.clone())[keys.SAMPLES], policy(obs.clone())[keys.SAMPLES])
    torch.testing.assert_close(restored.action_normalizer.mean, policy.action_normalizer.mean)
    assert not list(tmp_path.glob("ckpt/*.tmp"))  # written atomically
    # only plain data is stored: weights_only loading works
    assert torch.load(path, weights_only=True)["format"] == "tdhd_rl.policy/1"


class TestBadInputs:
    def setup_method(self):
        self.policy = make_policy(TINY, tokenizer=TOKENIZER, seed=0)

    def test_missing_camera(self):
        obs = observations()
        del obs[keys.camera_key("right_wrist")]
        with pytest.raises(KeyError, match="right_wrist"):
            self.policy(obs)

    def test_wrong_image_size(self):
        obs = observations(size=(32, 32))
        with pytest.raises(ValueError, match=r"expected uint8 images \[\*B, 3, 16, 16\], got \(3, 32, 32\)"):
            self.policy(obs)

    def test_unknown_token(self):
        obs = observations()
        obs[keys.INSTRUCTION] = NonTensorStack(*["suture the wound"] * 3)
        with pytest.raises(ValueError, match=r"outside the tokenizer's vocabulary: \['suture', 'wound'\]"):
            self.policy(obs)

    @pytest.mark.parametrize("field, value", [("variant", "pi1"), ("horizon", 0), ("tokens_per_view", 3), ("normalization", "minmax")])
    def test_bad_config(self, field, value):
        with pytest.raises(ValueError, match=field):
            PolicyConfig(**{field: value})


def test_spatial_softmax_finds_the_peak():
    from tdhd_rl.modules.prefix_encoder import SpatialSoftmax

    kp = SpatialSoftmax(1, 1)
    with torch.no_grad():
        kp.heat.weight.fill_(1.0)
        kp.heat.bias.zero_()
        kp.log_temperature.fill_(-3.0)  # sharp
    features = torch.zeros(1, 1, 9, 9)
    features[0, 0, 6, 2] = 10.0  # row 6 (y), column 2 (x) of a 9 x 9 map over [-1, 1]
    torch.testing.assert_close(kp(features)[0, 0], torch.tensor([-0.5, 0.5]), atol=1e-3, rtol=0)


@pytest.mark.parametrize("variant", ["pi0", "pi05"])
def test_keypoint_tokens(variant, tmp_path):
    policy = make_policy({**TINY, "variant": variant, "keypoints_per_view": 3}, tokenizer=TOKENIZER, seed=0)
    plain = make_policy({**TINY, "variant": variant}, tokenizer=TOKENIZER, seed=0)
    assert policy.encoder.num_prefix_tokens == plain.encoder.num_prefix_tokens + 3 * len(keys.CAMERAS)
    out = policy(observations())
    assert out[keys.SAMPLES].shape == (3, 2, 8, 14)
    obs = observations()
    obs[keys.NOISE_IN] = torch.randn(3, 2, 8, 14)
    restored = load_policy(save_policy(policy, tmp_path / "kp.pt"))
    assert torch.equal(restored(obs.clone())[keys.SAMPLES], policy(obs.clone())[keys.SAMPLES])
    with pytest.raises(ValueError, match="keypoints_per_view"):
        PolicyConfig(keypoints_per_view=-1)


@pytest.mark.parametrize("name", ["pi0", "pi05", "pi0_delta"])
def test_hydra_policy_configs(name):
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(overrides=[f"+policy={name}"])
    policy = make_policy(dict(cfg.policy), tokenizer=TOKENIZER)
    assert policy.config.variant == name.split("_")[0]
    assert policy.action_frame.is_absolute == (name != "pi0_delta")


def test_collector_runs_the_policy_in_front_of_the_gate():
    base = make_env("needle_reach", seed=0)
    policy = make_policy({"horizon": 30, "num_steps": 4}, tokenizer=TOKENIZER, seed=0)
    env = TransformedEnv(
        base, Compose(ChunkExecutor(horizon=30), policy.unnormalizer(), TDHDTransform(s_min=2, s_max=20))
    )
    collector = Collector(env, policy, frames_per_batch=2, total_frames=2, auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch[keys.SAMPLES].shape == (2, 2, 30, 14)
    steps = batch["next", keys.EXEC_STEPS]
    assert bool(((steps >= 1) & (steps <= 20)).all())


def test_gate_after_the_policy_then_unnormalize():
    policy = make_policy({**TINY, "normalization": "zscore"}, action_stats={
        "mean": torch.full((14,), 5.0), "std": torch.full((14,), 2.0), "q01": torch.zeros(14), "q99": torch.ones(14)},
        tokenizer=TOKENIZER, seed=0)
    full = TensorDictSequential(policy, TDHDTransform(s_min=1, s_max=8), policy.unnormalizer())
    out = full(observations())
    torch.testing.assert_close(out[keys.CHUNK], out[keys.SAMPLES][:, 0] * (2.0 + 1e-6) + 5.0)
    assert out[keys.EXEC_LEN].shape == (3,)


def test_the_suites_tokenizer_keeps_its_vocabulary():
    """The suites' instructions give the vocabulary the policy's default tokenizer had (so an
    untrained policy built from a seed has the same weights as before)."""
    assert make_policy(TINY, tokenizer=TOKENIZER).tokenizer.words == [
        "and", "cut", "free", "grasp", "hand", "holding", "instrument", "it", "left", "lesion", "lift", "midpoint",
        "move", "needle", "over", "right", "scissors", "the", "to", "up", "while", "with",
    ]


def test_make_policy_needs_a_tokenizer():
    with pytest.raises(ValueError, match="tokenizer=InstructionTokenizer"):
        make_policy(TINY, seed=0)


def test_custom_tokenizer_and_pretrained_stem_round_trip(tmp_path):
    from torch import nn

    class FrozenStem(nn.Module):
        """Stands for a locally stored pretrained encoder: [N, 3, H, W] uint8 -> [N, tokens, width]."""

        def __init__(self):
            super().__init__()
            self.proj = nn.Linear(3, 32)
            self.calls = 0

        def forward(self, images):
            self.calls += 1
            pooled = nn.functional.adaptive_avg_pool2d(images.float() / 255, 2).flatten(2).transpose(1, 2)
            return self.proj(pooled)

    tokenizer = InstructionTokenizer(["grab the suture needle", "cut the tissue"])
    stem = FrozenStem()
    policy = make_policy({**TINY, "tokens_per_view": 4}, tokenizer=tokenizer, pretrained_stem=stem, seed=0)
    obs = observations()
    obs[keys.INSTRUCTION] = NonTensorStack(*["cut the tissue"] * 3)
    policy(obs.clone())
    assert stem.calls == 1
    path = save_policy(policy, tmp_path / "p.pt")
    restored = load_policy(path, pretrained_stem=FrozenStem())
    assert restored.tokenizer.vocab == tokenizer.vocab
    obs[keys.NOISE_IN] = torch.randn(3, 2, 8, 14)
    assert torch.equal(restored(obs.clone())[keys.SAMPLES], policy(obs.clone())[keys.SAMPLES])


def _draw_in_child(sampler, queue):
    # a plain array: a tensor would travel by shared-memory handle, gone when the child exits
    queue.put(sampler.draw_noise(1, "cpu").numpy())


def test_policy_crosses_into_a_spawned_process():
    # collector worker processes (MultiSyncCollector, spawn) receive the policy through
    # torch.multiprocessing; its noise generator must arrive with its state
    import torch.multiprocessing as mp

    policy = make_policy(dict(TINY, num_samples=2), tokenizer=TOKENIZER, seed=3)
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    child = ctx.Process(target=_draw_in_child, args=(policy.sampler, queue))
    child.start()
    noise = queue.get(timeout=60)
    child.join(timeout=60)
    assert child.exitcode == 0
    torch.testing.assert_close(torch.from_numpy(noise), policy.sampler.draw_noise(1, "cpu"))  # the same next draw


def test_encoder_internals_do_not_leave_the_policy():
    policy = make_policy(TINY, tokenizer=TOKENIZER, seed=0)
    out = policy(observations())
    assert keys.POLICY not in out.keys() and set(keys.POLICY_INTERNALS).isdisjoint(out.keys(True, True))
    assert {keys.SAMPLES, keys.NOISE, keys.CHUNK} <= set(out.keys(True, True))
    # the encoder itself still writes them (FlowMatchingLoss reads them there)
    assert set(keys.POLICY_INTERNALS) <= set(policy.encoder(observations()).keys(True, True))
