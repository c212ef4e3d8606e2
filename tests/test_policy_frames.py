"""Frames of a policy's own states (perception DAgger): pretrain's ``takeover.checkpoint`` renders
labelled frames along a learned policy's rollouts, and train's ``localization_frames`` adds them
to the localization loss."""
import json

import h5py
import numpy as np
import pytest
import torch

from tdhd_rl import keys
from tdhd_rl.data.frames import POLICY_DRIVING, _takeover_step, frame_shard_path, frame_shards, load_frames
from tdhd_rl.envs import make_env, make_expert
from tdhd_rl.pretrain import run as pretrain
from tdhd_rl.testing import tiny_policy_config
from tdhd_rl.train import Trainer

TINY = tiny_policy_config(variant="pi0", image_size=[16, 16], stem_channels=[8, 16], num_steps=4)
LOCALIZE = {**TINY, "keypoints_per_view": 4, "localization_weight": 1.0}
TAKEOVER = {"max_step": 8, "execute": 3}


def train_cfg(data_dir, out_dir, **overrides):
    base = dict(policy=LOCALIZE, data_dir=str(data_dir), tasks=["needle_reach"], out_dir=str(out_dir), seed=0, steps=1,
                batch_size=4, warmup_steps=1, eval_every=1, ckpt_every=1, log_every=1, threads=1)
    base.update(overrides)
    return base


def frames_cfg(root, checkpoint, **overrides):
    base = dict(policy=LOCALIZE, suite="needle", tasks=["needle_reach"], frames_dir=str(root / "frames"),
                out_dir=str(root / "run"), episodes_per_task=4, episodes_per_shard=2, train_fraction=0.5,
                render_probability=1.0, seed=7, workers=1, steps=0, threads=1,
                takeover={"checkpoint": str(checkpoint), **TAKEOVER})
    base.update(overrides)
    return base


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """Labelled demonstrations, a policy trained one step on them, and frames of its rollouts."""
    from tdhd_rl.collect import run as collect

    root = tmp_path_factory.mktemp("policy_frames")
    collect(dict(suite="needle", tasks=["needle_reach"], episodes_per_task=2, train_fraction=0.5, out_dir=str(root / "demos"),
                 image_size=[16, 16], seed=0, max_attempts=3, workers=1))
    Trainer(train_cfg(root / "demos", root / "policy")).run()
    checkpoint = root / "policy" / "policy.pt"
    result = pretrain(frames_cfg(root, checkpoint))
    return root, checkpoint, result


def test_frames_follow_the_policy_for_its_steps_then_the_expert(rendered):
    root, checkpoint, result = rendered
    assert result == {"step": 0, "shards_rendered": 2}
    assert not (root / "run").exists()  # steps=0: frames only
    path = frame_shard_path(root / "frames", "needle_reach", 0)
    with h5py.File(path, "r") as f:
        seeds, steps, driving = f["episode_seed"][()], f["step"][()], f["policy_driving"][()]
        states = f["state"][()]
        assert json.loads(f.attrs["takeover_checkpoint"]) == str(checkpoint) and f.attrs["takeover_execute"] == 3
    for seed in np.unique(seeds):
        k = _takeover_step({"checkpoint": str(checkpoint), **TAKEOVER}, "needle_reach", int(seed))
        mine = seeds == seed
        # every observation kept (render_probability 1): the states the policy reached are steps 1..k
        assert list(steps[mine][driving[mine]]) == list(range(1, k + 1))
    # where the policy drove, the arms are not where the expert's episode of the same seed has them
    seed = int(seeds[driving][0])
    k = _takeover_step({"checkpoint": str(checkpoint), **TAKEOVER}, "needle_reach", seed)
    env = make_env("needle_reach", privileged=True, image_size=(16, 16), observation="image+state")
    env.set_seed(seed)
    expert = env.rollout(k, make_expert(env))["next", keys.STATE][k - 1].numpy()
    policy_state = states[(seeds == seed) & (steps == k)][0]
    assert np.abs(policy_state - expert).max() > 1e-4
    frames, _ = load_frames([path])
    assert frames.get(POLICY_DRIVING).sum() == driving.sum()


def test_frames_of_other_takeover_settings_are_refused(rendered):
    root, checkpoint, _ = rendered
    with pytest.raises(ValueError, match="rendered with other settings.*takeover"):
        pretrain(frames_cfg(root, checkpoint, takeover={"checkpoint": str(checkpoint), "max_step": 9, "execute": 3}))
    with pytest.raises(ValueError, match="rendered with other settings.*takeover"):
        pretrain(frames_cfg(root, checkpoint, takeover={"checkpoint": None}))
    with pytest.raises(FileNotFoundError, match="takeover.checkpoint .*missing.pt does not exist"):
        pretrain(frames_cfg(root, checkpoint, takeover={"checkpoint": str(root / "missing.pt")}))
    with pytest.raises(ValueError, match="takeover.max_step has no entry for task 'needle_reach'"):
        pretrain(frames_cfg(root, checkpoint, takeover={"checkpoint": str(checkpoint), "max_step": {"needle_pick": 3}}))
    with pytest.raises(ValueError, match=r"reads \[16, 16\] views; the frames are rendered at policy.image_size=\[24, 24\]"):
        pretrain(frames_cfg(root, checkpoint, policy={**LOCALIZE, "image_size": [24, 24]}))


def test_training_adds_the_frames_to_the_localization_loss(rendered, tmp_path):
    root, _, _ = rendered
    run = Trainer(train_cfg(root / "demos", tmp_path / "run", localization_frames=str(root / "frames"), steps=2))
    assert run.frames.shape[0] > 0 and run.val_frames.shape[0] > 0
    assert frame_shards(root / "frames", "train") == [frame_shard_path(root / "frames", "needle_reach", 0)]
    # the frames term: the localization loss of the stem and head on a batch of frames, with gradients to both
    loss = run._frames_loss()
    loss.backward()
    assert loss > 0 and run.policy.encoder.stem.body[0].weight.grad.abs().sum() > 0
    assert run.policy.encoder.localization_head.normalizer.mean.grad is None  # (statistics are buffers)
    run.policy.zero_grad(set_to_none=True)
    result = run.run()
    assert result["loss_localization_frames"] > 0
    for cam in keys.CAMERAS:
        assert result[f"val_frames_localization_mm/{cam}"] > 0
        assert result[f"val_frames_localization_mm/policy_states/{cam}"] > 0


def test_frames_need_a_head_and_shards(rendered, tmp_path):
    root, _, _ = rendered
    with pytest.raises(ValueError, match="localization_frames=.*trains the localization head, which policy.localization_weight=0"):
        Trainer(train_cfg(root / "demos", tmp_path / "a", policy=TINY, localization_frames=str(root / "frames")))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"no frame shards in .*empty \(render them with python -m tdhd_rl.pretrain"):
        Trainer(train_cfg(root / "demos", tmp_path / "b", localization_frames=str(tmp_path / "empty")))


def test_locate_is_the_heads_estimate_from_the_views_alone(rendered):
    root, checkpoint, _ = rendered
    from tdhd_rl.modules import load_policy

    policy = load_policy(checkpoint).eval()
    frames, _ = load_frames(frame_shards(root / "frames", "val"))
    batch = frames[:3].exclude(POLICY_DRIVING)  # no instruction: the stem and head need none
    head = policy.encoder.localization_head
    points = torch.stack([policy.encoder.stem.encode(batch.get(keys.camera_key(cam)))[1] for cam in policy.config.cameras], 1)
    expected = head(points, policy.encoder.state_normalizer.normalize(batch.get(keys.STATE).float()))
    torch.testing.assert_close(policy.encoder.locate(batch), expected)
