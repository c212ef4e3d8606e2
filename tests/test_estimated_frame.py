"""The estimated object frame (``delta_reference="estimate"``): an image policy's TCP targets
relative to its own localization head's estimate of the suite's object point."""
import pytest
import torch
from tensordict.nn import TensorDictSequential

from tdhd_rl import keys
from tdhd_rl.envs.tasks import SUITES, instructions
from tdhd_rl.language import InstructionTokenizer
from tdhd_rl.modules import FlowMatchingLoss, PolicyConfig, load_policy, make_policy, save_policy
from tdhd_rl.testing import tiny_policy_config
from tdhd_rl.transforms import FixedHorizon, UnnormalizeChunk

from test_localization import batch, labelled, train_cfg  # noqa: F401 (the labelled fixture)

TOKENIZER = InstructionTokenizer(instructions())
D = 9  # the needle suite's tracked layout: midpoint, tip, swage
POS_ACTION = (0, 1, 2, 7, 8, 9)
MIDPOINT = SUITES["needle"].object_frame_dims(POS_ACTION)  # both arms relative to the midpoint: (0, 1, 2) x 2
ESTIMATE = {**tiny_policy_config(variant="pi0", image_size=[16, 16], stem_channels=[8, 16], num_steps=4),
            "keypoints_per_view": 4, "localization_weight": 1.0, "localization_dim": D, "normalization": "zscore",
            "delta_reference": "estimate", "delta_action_dims": POS_ACTION, "delta_state_dims": MIDPOINT}


def policy(**overrides):
    return make_policy({**ESTIMATE, **overrides}, tokenizer=TOKENIZER, seed=0)


@pytest.mark.parametrize("fields, match", [
    ({"localization_weight": 0.0, "localization_dim": None}, r"needs the head \(localization_weight > 0"),
    ({"estimate_cameras": ("top",)}, r"estimate_cameras must be distinct cameras of the policy \['exterior'.*got \['top'\]"),
    ({"estimate_cameras": ("left_wrist", "left_wrist")}, "must be distinct cameras"),
    ({"delta_reference": "state", "delta_state_dims": (12, 13, 14, 18, 19, 20), "estimate_cameras": ("left_wrist",)},
     r"estimate_cameras=\['left_wrist'\] are only read with delta_reference='estimate'"),
    ({"delta_state_dims": (0, 1, 2, 0, 1, 9)}, r"delta_state_dims must be indices in \[0, 9\)"),
])
def test_bad_estimated_frames_are_named(fields, match):
    with pytest.raises(ValueError, match=match):
        PolicyConfig(**{**ESTIMATE, **fields})


@pytest.mark.parametrize("cameras", [(), ("left_wrist",)])
def test_the_chunk_is_made_absolute_against_the_heads_estimate(cameras, tmp_path):
    p = load_policy(save_policy(policy(estimate_cameras=cameras), tmp_path / "p.pt")).eval()  # the frame survives the checkpoint
    assert p.action_frame.reference == "estimate" and p.config.estimate_cameras == cameras
    assert p.encoder.num_prefix_tokens == policy(estimate_cameras=cameras).encoder.num_prefix_tokens
    obs = batch(n=3, labels=False).exclude(keys.CHUNK)
    full = TensorDictSequential(p, FixedHorizon(s=4), p.unnormalizer())
    out = full(obs.clone())
    # the estimate: the head on each view's keypoints, averaged over the chosen views, in metres
    enc = p.encoder(obs.clone(), keypoints=True)
    views = [keys.CAMERAS.index(c) for c in cameras] or list(range(len(keys.CAMERAS)))
    head = p.encoder.localization_head
    expected_estimate = head.normalizer.unnormalize(head(enc[keys.KEYPOINTS], enc[keys.NORM_STATE])[:, views].mean(1))
    torch.testing.assert_close(out[keys.OBJECT_ESTIMATE], expected_estimate)
    expected = p.action_normalizer.unnormalize(out[keys.SAMPLES][:, 0])
    expected[..., list(POS_ACTION)] += expected_estimate[:, None, list(MIDPOINT)]
    torch.testing.assert_close(out[keys.CHUNK], expected)
    # the internals stay behind; the estimate travels with the chunk, and the unnormalizer needs it
    assert keys.KV_CACHE not in out.keys(True)
    with pytest.raises(KeyError, match=r"relative to the estimate; it needs the policy's object estimate.*'object_estimate'"):
        UnnormalizeChunk(p.action_normalizer, action_frame=p.action_frame)(
            TensorDictSequential(p, FixedHorizon(s=4))(obs.clone()).exclude(keys.OBJECT_ESTIMATE))
    # asking for extra outputs keeps the estimate among them
    p.set_extra_outputs([keys.CLEAN_ESTIMATES])
    assert keys.OBJECT_ESTIMATE in p(obs.clone()).keys(True)


def test_real_time_chunking_refuses_the_estimated_frame():
    from tdhd_rl.transforms import RealTimeChunking

    with pytest.raises(ValueError, match="estimated object frame.*cannot be guided"):
        RealTimeChunking(policy().unnormalizer())


def test_the_loss_target_is_relative_to_the_estimate(monkeypatch):
    # with the estimate token silenced, chunks (estimate + d) train alike for any estimate
    p = policy()
    torch.nn.init.zeros_(p.encoder.estimate_embed.weight)
    torch.nn.init.zeros_(p.encoder.estimate_embed.bias)
    data = batch(n=4)
    d = data[keys.CHUNK].clone() * 0.01
    losses = []
    for shift in (0.0, 0.03):
        normalized = torch.full((4, D), shift)
        monkeypatch.setattr(p.encoder, "object_estimate", lambda points, norm_state, e=normalized: e)
        metres = p.encoder.localization_head.normalizer.unnormalize(normalized)
        chunk = d.clone()
        chunk[..., list(POS_ACTION)] += metres[:, None, list(MIDPOINT)]
        data[keys.CHUNK] = chunk
        losses.append(FlowMatchingLoss(p, generator=torch.Generator().manual_seed(0))(data)["loss_flow"])
    torch.testing.assert_close(losses[0], losses[1])


def test_the_action_loss_cannot_move_the_reference():
    p = policy().train()
    td = p.encoder(batch(n=2).select(*p.encoder.in_keys, strict=False))
    assert td[keys.KV_CACHE].requires_grad and not td[keys.OBJECT_ESTIMATE].requires_grad


def test_train_fills_the_frame_and_its_statistics_come_from_the_labels(labelled, tmp_path):  # noqa: F811
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from tdhd_rl.config_schema import TrainConfig, checked
    from tdhd_rl.modules.normalization import compute_stats
    from tdhd_rl.train import Trainer

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        composed = compose(config_name="train", overrides=["policy=pi0_localize_estimate", "out_dir=/tmp/unused"])
    composed = checked(TrainConfig, composed)["policy"]
    assert composed["delta_reference"] == "estimate" and list(composed["delta_state_dims"]) == []
    small = {**{k: v for k, v in ESTIMATE.items() if k not in ("localization_dim", "delta_state_dims")},
             "delta_state_dims": [], "estimate_cameras": ["left_wrist"]}
    trainer = Trainer(train_cfg(labelled, tmp_path / "run", policy=small))
    assert trainer.policy.config.delta_state_dims == MIDPOINT
    sample = trainer.train_set.buffer[:][0]
    rel = trainer.train_set.delta_targets(trainer.policy.action_frame)
    expected = sample[keys.CHUNK][0].clone()
    expected[list(POS_ACTION)] -= sample[keys.OBJECT_LABELS][list(MIDPOINT)]
    torch.testing.assert_close(rel[0], expected)
    torch.testing.assert_close(trainer.policy.action_normalizer.mean, compute_stats(rel)["mean"])
    trainer.run()
    restored = load_policy(tmp_path / "run" / "policy.pt")
    assert restored.config.delta_reference == "estimate" and restored.config.estimate_cameras == ("left_wrist",)


def test_evaluation_executes_chunks_in_the_estimated_frame(tmp_path):
    from test_evaluate import eval_cfg
    from tdhd_rl.evaluate import evaluate

    checkpoint = save_policy(policy(horizon=12), tmp_path / "policy.pt")
    metrics = evaluate(eval_cfg(checkpoint, tmp_path / "eval", "fixed", **{"strategy.s": 5}))
    assert metrics["episodes"] == 3


def test_the_staged_estimate_config_normalizes_each_stage_relative_to_the_labels(labelled, tmp_path):  # noqa: F811
    # pi0_localize_estimate_staged (the tissue image recipe): the estimated frame with one row of
    # action statistics per stage, each of the targets relative to the labels
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    from tdhd_rl.config_schema import TrainConfig, checked
    from tdhd_rl.modules.normalization import compute_stats
    from tdhd_rl.train import Trainer

    conf = str(Path(__file__).resolve().parents[1] / "conf")
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        composed = compose(config_name="train", overrides=["policy=pi0_localize_estimate_staged", "out_dir=/tmp/unused"])
    composed = checked(TrainConfig, composed)["policy"]
    assert composed["delta_reference"] == "estimate" and composed["stage_stats"] and list(composed["stats_instructions"]) == []
    small = {**{k: v for k, v in ESTIMATE.items() if k not in ("localization_dim", "delta_state_dims")},
             "delta_state_dims": [], "stage_stats": True, "stats_instructions": []}
    trainer = Trainer(train_cfg(labelled, tmp_path / "run", policy=small))
    suite = SUITES["needle"]
    assert trainer.policy.config.stats_instructions == tuple(suite.instructions[s] for s in suite.stages)
    rel = trainer.train_set.delta_targets(trainer.policy.action_frame)
    mean = trainer.policy.action_normalizer.mean
    assert mean.shape == (len(suite.stages), 14)
    # the collection holds reach episodes only: the reach row is theirs, the stages without samples pool them
    torch.testing.assert_close(mean[0], compute_stats(rel)["mean"])
    torch.testing.assert_close(mean[1], mean[0])
    trainer.run()
    restored = load_policy(tmp_path / "run" / "policy.pt")
    assert restored.config.stage_stats and restored.config.delta_reference == "estimate"
