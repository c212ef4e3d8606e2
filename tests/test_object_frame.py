"""The object action frame (``PolicyConfig.delta_reference="object"``): TCP targets predicted
relative to a tracked point of the object (the suite's ``object_frame``), trained, saved and
executed against the tracked state the chunk was predicted from."""
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs import Compose, TransformedEnv

from tdhd_rl import keys
from tdhd_rl.envs import make_env
from tdhd_rl.envs.tasks import SUITES
from tdhd_rl.modules import ActionFrame, FlowMatchingLoss, PolicyConfig, compute_stats, load_policy, make_policy, save_policy
from tdhd_rl.transforms import ChunkExecutor, FixedHorizon, UnnormalizeChunk
from tests.test_observation_policy import D, config, observations, state_collection, state_data, train_cfg  # noqa: F401
from tests.test_policy import TOKENIZER

POS_ACTION = (0, 1, 2, 7, 8, 9)
CONF = str(Path(__file__).resolve().parents[1] / "conf")


def test_each_suite_names_the_point_each_arm_is_relative_to():
    needle, tissue = SUITES["needle"], SUITES["tissue"]
    mid, lesion, cut = (needle.tracked_slices["midpoint"], tissue.tracked_slices["lesion_point"],
                        tissue.tracked_slices["cut_target"])
    assert needle.object_frame_dims(POS_ACTION) == (*range(mid.start, mid.stop), *range(mid.start, mid.stop))
    assert tissue.object_frame_dims(POS_ACTION) == (*range(lesion.start, lesion.stop), *range(cut.start, cut.stop))
    with pytest.raises(ValueError, match=r"action dim 3 \(left_rot\) has no reference in the needle suite's object_frame"):
        needle.object_frame_dims((0, 3))


def test_round_trip_against_the_tracked_state_and_its_absence_is_named():
    dims = SUITES["needle"].object_frame_dims(POS_ACTION)
    frame = ActionFrame(POS_ACTION, dims, reference="object")
    chunk, state, tracked = torch.randn(4, 8, 14), torch.randn(4, 28), torch.randn(4, D)
    delta = frame.to_delta(chunk, state, tracked)
    torch.testing.assert_close(delta[..., list(POS_ACTION)], chunk[..., list(POS_ACTION)] - tracked[:, None, list(dims)])
    other = [d for d in range(14) if d not in POS_ACTION]
    assert torch.equal(delta[..., other], chunk[..., other])
    torch.testing.assert_close(frame.to_absolute(delta, state, tracked), chunk)
    # K samples share the tracked state
    samples = torch.randn(4, 2, 8, 14)
    torch.testing.assert_close(frame.to_absolute(samples, None, tracked)[:, 1], frame.to_absolute(samples[:, 1], None, tracked))
    with pytest.raises(KeyError, match=r"reference 'object'.*'observation', 'tracked'"):
        frame.to_delta(chunk, state, None)
    with pytest.raises(ValueError, match="reference must be one of"):
        ActionFrame(POS_ACTION, dims, reference="world")


@pytest.mark.parametrize("fields, match", [
    ({"delta_reference": "object", "observation": "image"}, r"delta_reference='object'.*needs 'state'.*observation='image'"),
    ({"delta_reference": "tracked", "observation": "state", "tracked_dim": D}, r"delta_reference must be one of \('state', 'object', 'estimate'\), got 'tracked'"),
    ({"delta_reference": "object", "observation": "state", "tracked_dim": D, "delta_action_dims": (0,), "delta_state_dims": (D,)},
     rf"delta_state_dims must be indices in \[0, {D}\), got \[{D}\]"),
])
def test_bad_object_frames_are_named(fields, match):
    with pytest.raises(ValueError, match=match):
        PolicyConfig(**fields)


def object_config(**overrides):
    return config("state", variant="pi0", delta_reference="object", delta_action_dims=POS_ACTION,
                  delta_state_dims=SUITES["needle"].object_frame_dims(POS_ACTION), **overrides)


def test_the_loss_target_is_relative_to_the_tracked_point():
    # an object-frame policy on chunks (midpoint + d) trains exactly as an absolute one on chunks d
    obs = observations("state", batch=4)
    d = torch.randn(4, 8, 14) * 0.1
    cfg = object_config()
    offset = ActionFrame(POS_ACTION, cfg["delta_state_dims"], "object").to_absolute(torch.zeros(4, 8, 14), None, obs[keys.TRACKED])
    absolute = make_policy({k: v for k, v in cfg.items() if not k.startswith("delta_")}, tokenizer=TOKENIZER, seed=0)
    relative = make_policy(cfg, tokenizer=TOKENIZER, seed=0)
    relative.load_state_dict(absolute.state_dict())
    a, b = obs.clone(), obs.clone()
    a[keys.CHUNK], b[keys.CHUNK] = d, d + offset
    la = FlowMatchingLoss(absolute, generator=torch.Generator().manual_seed(0))(a)["loss"]
    lb = FlowMatchingLoss(relative, generator=torch.Generator().manual_seed(0))(b)["loss"]
    torch.testing.assert_close(la, lb)


def test_unnormalizer_adds_the_tracked_point_back_and_needs_it(tmp_path):
    policy = make_policy(object_config(normalization="zscore"), tokenizer=TOKENIZER, seed=0)
    policy = load_policy(save_policy(policy, tmp_path / "p.pt"))  # the frame survives the checkpoint
    assert policy.action_frame.reference == "object"
    full = TensorDictSequential(policy, FixedHorizon(s=4), policy.unnormalizer())
    obs = observations("state")
    out = full(obs.clone())
    expected = out[keys.SAMPLES][:, 0] * (1.0 + 1e-6)
    expected[..., list(POS_ACTION)] += obs[keys.TRACKED][:, None, list(policy.config.delta_state_dims)]
    torch.testing.assert_close(out[keys.CHUNK], expected)
    with pytest.raises(KeyError, match=r"relative to the object.*'observation', 'tracked'"):
        UnnormalizeChunk(policy.action_normalizer, action_frame=policy.action_frame)(out.exclude(keys.TRACKED))


def test_an_object_frame_policy_sends_the_arms_to_the_tracked_midpoint():
    # an untrained object-frame policy whose relative output is ~0 commands the reported midpoint
    cfg = {**object_config(), "horizon": 10, "num_steps": 2, "normalization": "zscore"}
    policy = make_policy(cfg, action_stats={"mean": torch.zeros(14), "std": torch.full((14,), 1e-9),
                                            "q01": torch.zeros(14), "q99": torch.ones(14)}, tokenizer=TOKENIZER, seed=0)
    env = TransformedEnv(make_env("needle_reach", seed=0, privileged=True, observation="state"),
                         Compose(ChunkExecutor(horizon=10), policy.unnormalizer(), FixedHorizon(s=3)))
    td = env.reset()
    midpoint = td[keys.TRACKED][SUITES["needle"].tracked_slices["midpoint"]].clone()
    nxt = env.step(policy(td.clone()))["next"]
    # the arms start ~5 cm away: the velocity limit (the reported safety layer) shortens the step,
    # and each arm's setpoint moves straight toward the midpoint
    assert nxt[keys.SAFETY, "velocity"].item()
    for side, dims in (("left", slice(12, 15)), ("right", slice(18, 21))):
        tcp = td[keys.STATE][dims]
        step, goal = nxt[keys.PRIVILEGED, f"target_{side}_pos"] - tcp, midpoint - tcp
        assert torch.nn.functional.cosine_similarity(step, goal, dim=0) > 0.999 and step.norm() < goal.norm()


def test_pi0_object_composes_and_train_fills_the_frame_from_the_suite(state_data, tmp_path):
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from tdhd_rl.config_schema import TrainConfig, checked
    from tdhd_rl.train import Trainer

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        composed = compose(config_name="train", overrides=["policy=pi0_object", "out_dir=/tmp/unused"])
    policy_cfg = checked(TrainConfig, composed)["policy"]
    assert policy_cfg["delta_reference"] == "object" and list(policy_cfg["delta_state_dims"]) == []
    root, episodes = state_data()
    small = {**train_cfg(root, "")["policy"], **{k: OmegaConf.to_object(v) if OmegaConf.is_config(v) else v
                                                 for k, v in policy_cfg.items() if k.startswith("delta_")}}
    trainer = Trainer(train_cfg(root, tmp_path / "run", policy=small))
    dims = SUITES["needle"].object_frame_dims(POS_ACTION)
    assert trainer.policy.config.delta_state_dims == dims
    # the action statistics are those of the chunk targets relative to the sample's midpoint
    frame = ActionFrame(POS_ACTION, dims, "object")
    sample = trainer.train_set.buffer[:][0]
    rel = trainer.train_set.delta_targets(frame)
    expected = sample[keys.CHUNK][0].clone()
    expected[list(POS_ACTION)] -= sample[keys.TRACKED][list(dims)]
    torch.testing.assert_close(rel[0], expected)
    torch.testing.assert_close(trainer.policy.action_normalizer.mean, compute_stats(rel)["mean"])
    trainer.run()
    restored = load_policy(tmp_path / "run" / "policy.pt")
    assert restored.config.delta_reference == "object" and restored.config.delta_state_dims == dims


@pytest.mark.parametrize("name, staged", [("pi05_object", False), ("pi05_object_staged", True)])
def test_pi05_object_configs_put_the_object_frame_on_pi05_state(name, staged):
    from hydra import compose, initialize_config_dir

    from tdhd_rl.config_schema import TrainConfig, checked

    def policy(choice):
        with initialize_config_dir(config_dir=CONF, version_base="1.3"):
            return dict(checked(TrainConfig, compose(
                config_name="train", overrides=[f"policy={choice}", "out_dir=/tmp/unused"]))["policy"])

    cfg, model, frame = policy(name), policy("pi05_state"), policy("pi0_object_staged" if staged else "pi0_object")
    assert {k: cfg[k] for k in model} == model          # pi05_state's model: variant, normalization, sizes
    assert cfg["variant"] == "pi05" and cfg["normalization"] == "quantile"
    assert {k: cfg[k] for k in frame if k.startswith(("delta_", "relative_", "stage", "stats"))} == \
        {k: v for k, v in frame.items() if k.startswith(("delta_", "relative_", "stage", "stats"))}
    assert bool(cfg.get("stage_stats")) is staged


# -- relative geometry tokens (PolicyConfig.relative_tracked) -------------------------------------
def test_each_suite_pairs_each_arm_with_its_point():
    needle, tissue = SUITES["needle"], SUITES["tissue"]
    tcp = (12, 13, 14, 18, 19, 20)  # STATE_LAYOUT's left / right TCP positions
    assert needle.relative_dims() == (tcp, needle.object_frame_dims(POS_ACTION))
    assert tissue.relative_dims() == (tcp, tissue.object_frame_dims(POS_ACTION))


def relative_config(**overrides):
    state, tracked = SUITES["needle"].relative_dims()
    return config("state", relative_tracked=True, relative_state_dims=state, relative_tracked_dims=tracked, **overrides)


@pytest.mark.parametrize("fields, match", [
    ({"relative_tracked": True, "observation": "image"}, r"relative_tracked=True reads .*needs 'state'.*'image'"),
    ({"relative_tracked": True, "observation": "state", "tracked_dim": D}, r"needs relative_state_dims and relative_tracked_dims .* got \[\] and \[\]"),
    ({"relative_tracked": True, "observation": "state", "tracked_dim": D, "relative_state_dims": (12, 13, 14),
      "relative_tracked_dims": (0, 1, D)}, rf"relative_tracked_dims must be indices in \[0, {D}\), got \[0, 1, {D}\]"),
    ({"relative_state_dims": (12, 13, 14)}, "only read with relative_tracked=True"),
])
def test_bad_relative_geometry_is_named(fields, match):
    with pytest.raises(ValueError, match=match):
        PolicyConfig(**fields)


def test_relative_tokens_see_the_instrument_to_target_vector(tmp_path):
    cfg = relative_config()
    plain = make_policy(config("state"), tokenizer=TOKENIZER, seed=0)
    policy = make_policy(cfg, tokenizer=TOKENIZER, seed=0, relative_stats={
        "mean": torch.full((6,), 0.01), "std": torch.full((6,), 0.02), "q01": -torch.ones(6), "q99": torch.ones(6)})
    assert policy.encoder.num_prefix_tokens == plain.encoder.num_prefix_tokens + 2  # one per arm
    obs = observations("state", batch=2)
    sd, td = list(cfg["relative_state_dims"]), list(cfg["relative_tracked_dims"])
    relative = obs[keys.TRACKED][:, td] - obs[keys.STATE][:, sd]
    tokens = policy.encoder._tracked(obs, obs[keys.STATE].float())
    torch.testing.assert_close(tokens[:, -2:], policy.encoder.relative_embed(policy.encoder.relative_normalizer.normalize(relative)))
    # moving the arms and the object together leaves the relative tokens as they were
    moved = obs.clone()
    shift = torch.tensor([0.01, -0.02, 0.005])
    moved[keys.TRACKED] = moved[keys.TRACKED] + shift.repeat(3)
    moved[keys.STATE][:, sd] += shift.repeat(2)
    torch.testing.assert_close(policy.encoder._tracked(moved, moved[keys.STATE].float())[:, -2:], tokens[:, -2:])
    # the statistics travel with the checkpoint
    restored = load_policy(save_policy(policy, tmp_path / "p.pt"))
    torch.testing.assert_close(restored.encoder.relative_normalizer.std, torch.full((6,), 0.02))
    out = restored(observations("state", batch=2))
    assert out[keys.SAMPLES].shape[-1] == 14


def test_train_fills_the_relative_geometry_and_its_statistics(state_data, tmp_path):
    from tdhd_rl.train import Trainer

    root, _ = state_data()
    policy_cfg = {**train_cfg(root, "")["policy"], "relative_tracked": True}
    trainer = Trainer(train_cfg(root, tmp_path / "run", policy=policy_cfg))
    sd, td = SUITES["needle"].relative_dims()
    assert trainer.policy.config.relative_state_dims == sd and trainer.policy.config.relative_tracked_dims == td
    data = trainer.train_set.buffer[:]
    relative = data[keys.TRACKED][:, list(td)].float() - data[keys.STATE][:, list(sd)].float()
    torch.testing.assert_close(trainer.policy.encoder.relative_normalizer.mean, compute_stats(relative)["mean"])
    trainer.run()
    assert load_policy(tmp_path / "run" / "policy.pt").config.relative_tracked


@pytest.mark.parametrize("normalization", ["zscore", "quantile"])
def test_to_policy_space_inverts_to_env_space(normalization):
    # the map a guided sampler needs: a previous chunk's absolute actions in the new chunk's space
    policy = make_policy(object_config(normalization=normalization), tokenizer=TOKENIZER, seed=0)
    unnormalize, obs = policy.unnormalizer(), observations("state")
    chunk = torch.randn(obs.shape[0], 3, policy.config.horizon, 14, generator=torch.Generator().manual_seed(0))
    absolute = unnormalize.to_env_space(chunk, obs)
    assert not torch.allclose(absolute, chunk)
    torch.testing.assert_close(unnormalize.to_policy_space(absolute, obs), chunk, rtol=1e-4, atol=1e-4)
