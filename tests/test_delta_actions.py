"""Delta actions (openpi's DeltaActions): TCP positions predicted relative to the observed state."""
import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs import Compose, TransformedEnv

from tdhd_rl import keys
from tdhd_rl.envs import make_env
from tdhd_rl.envs import ACTION_LAYOUT, STATE_LAYOUT
from tdhd_rl.envs.tasks.spec import layout_start
from tdhd_rl.modules import ActionFrame, FlowMatchingLoss, PolicyConfig, compute_stats, load_policy, make_policy, save_policy
from tdhd_rl.transforms import ChunkExecutor, FixedHorizon, UnnormalizeChunk
from tests.test_policy import TINY, TOKENIZER, observations

POS_ACTION = (0, 1, 2, 7, 8, 9)
POS_STATE = (12, 13, 14, 18, 19, 20)
DELTA = {"delta_action_dims": POS_ACTION, "delta_state_dims": POS_STATE}


def test_dims_are_the_tcp_positions_of_the_layouts():
    # the dims conf/policy/pi0.yaml names are the left/right TCP positions of both layouts
    assert POS_ACTION == (*range(layout_start(ACTION_LAYOUT, "left_pos"), 3), *range(layout_start(ACTION_LAYOUT, "right_pos"), 10))
    tcp = layout_start(STATE_LAYOUT, keys.TCP_POSE)
    assert POS_STATE == (tcp, tcp + 1, tcp + 2, tcp + 6, tcp + 7, tcp + 8)


def test_round_trip_and_broadcast_over_samples():
    frame = ActionFrame(POS_ACTION, POS_STATE)
    chunk = torch.randn(4, 8, 14)
    state = torch.randn(4, 28)
    delta = frame.to_delta(chunk, state)
    # the relative dims moved by the state at every chunk step, the others did not
    torch.testing.assert_close(delta[..., list(POS_ACTION)], chunk[..., list(POS_ACTION)] - state[:, None, list(POS_STATE)])
    other = [d for d in range(14) if d not in POS_ACTION]
    assert torch.equal(delta[..., other], chunk[..., other])
    torch.testing.assert_close(frame.to_absolute(delta, state), chunk)
    # K samples [B, K, H, A] share the state [B, S]
    samples = torch.randn(4, 2, 8, 14)
    out = frame.to_absolute(samples, state)
    for k in range(2):
        torch.testing.assert_close(out[:, k], frame.to_absolute(samples[:, k], state))
    # unbatched
    torch.testing.assert_close(frame.to_absolute(chunk[0], state[0]), frame.to_absolute(chunk, state)[0])


def test_absolute_frame_is_the_identity():
    frame = ActionFrame()
    chunk = torch.randn(2, 8, 14)
    assert frame.is_absolute and frame.to_delta(chunk, None) is chunk and frame.to_absolute(chunk, None) is chunk


@pytest.mark.parametrize("fields, match", [
    ({"delta_action_dims": (0, 1), "delta_state_dims": (12,)}, "same length"),
    ({"delta_action_dims": (0, 14), "delta_state_dims": (12, 13)}, r"delta_action_dims must be distinct indices in \[0, 14\), got \[0, 14\]"),
    ({"delta_action_dims": (0, 0), "delta_state_dims": (12, 13)}, "delta_action_dims"),
    ({"delta_action_dims": (0,), "delta_state_dims": (28,)}, r"delta_state_dims .* got \[28\]"),
])
def test_bad_dims_are_named(fields, match):
    with pytest.raises(ValueError, match=match):
        PolicyConfig(**fields)


def test_the_loss_target_is_relative_to_the_state():
    # a delta policy on chunks (state + d) trains exactly as an absolute policy on chunks d
    obs = observations(4)
    d = torch.randn(4, 8, 14) * 0.1
    offset = ActionFrame(POS_ACTION, POS_STATE).to_absolute(torch.zeros(4, 8, 14), obs[keys.STATE])
    absolute = make_policy({**TINY, "variant": "pi0"}, tokenizer=TOKENIZER, seed=0)
    delta = make_policy({**TINY, "variant": "pi0", **DELTA}, tokenizer=TOKENIZER, seed=0)
    delta.load_state_dict(absolute.state_dict())
    a = obs.clone()
    a[keys.CHUNK] = d
    b = obs.clone()
    b[keys.CHUNK] = d + offset
    la = FlowMatchingLoss(absolute, generator=torch.Generator().manual_seed(0))(a)["loss"]
    lb = FlowMatchingLoss(delta, generator=torch.Generator().manual_seed(0))(b)["loss"]
    torch.testing.assert_close(la, lb)


def test_unnormalizer_adds_the_state_back_and_needs_it():
    policy = make_policy({**TINY, "normalization": "zscore", **DELTA}, tokenizer=TOKENIZER, seed=0)
    full = TensorDictSequential(policy, FixedHorizon(s=4), policy.unnormalizer())
    obs = observations()
    out = full(obs.clone())
    expected = out[keys.SAMPLES][:, 0] * (1.0 + 1e-6)
    expected[..., list(POS_ACTION)] += obs[keys.STATE][:, None, list(POS_STATE)]
    torch.testing.assert_close(out[keys.CHUNK], expected)
    unnormalize = UnnormalizeChunk(policy.action_normalizer, action_frame=policy.action_frame)
    td = out.exclude(keys.STATE)
    with pytest.raises(KeyError, match="relative to the state.*'observation', 'state'"):
        unnormalize(td)


def test_checkpoint_keeps_the_frame(tmp_path):
    policy = make_policy({**TINY, **DELTA}, tokenizer=TOKENIZER, seed=0)
    restored = load_policy(save_policy(policy, tmp_path / "p.pt"))
    assert restored.config.delta_action_dims == POS_ACTION
    assert torch.equal(restored.action_frame.state_dims, torch.tensor(POS_STATE))


def test_a_delta_policy_drives_the_env_with_absolute_targets():
    # an untrained delta policy whose relative output is ~0 commands the current TCP position
    policy = make_policy({"horizon": 10, "num_steps": 2, "variant": "pi0", "normalization": "zscore", **DELTA},
                         action_stats={"mean": torch.zeros(14), "std": torch.full((14,), 1e-9),
                                       "q01": torch.zeros(14), "q99": torch.ones(14)}, tokenizer=TOKENIZER, seed=0)
    env = TransformedEnv(make_env("needle_reach", seed=0, privileged=True),
                         Compose(ChunkExecutor(horizon=10), policy.unnormalizer(), FixedHorizon(s=3)))
    td = env.reset()
    state = td[keys.STATE].clone()
    nxt = env.step(policy(td.clone()))["next"]
    # the arms were sent (and hold) the TCP positions they were at when the chunk was predicted
    for side, dims in (("left", slice(0, 3)), ("right", slice(3, 6))):
        target = nxt[keys.PRIVILEGED, f"target_{side}_pos"]
        torch.testing.assert_close(target, state[list(POS_STATE)][dims], atol=1e-5, rtol=0)
