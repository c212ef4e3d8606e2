"""Localization pretraining: labelled frames rendered from expert episodes, the stem and head
trained on them, and a policy started from the stem file (train init_stem=)."""
import h5py
import pytest
import torch

from tdhd_rl import keys
from tdhd_rl.data.frames import frame_shard_path, load_frames
from tdhd_rl.envs import make_env, make_expert
from tdhd_rl.pretrain import MANIFEST, STEM, Pretrainer
from tdhd_rl.testing import tiny_policy_config
from tdhd_rl.train import Trainer

TINY = tiny_policy_config(variant="pi0", image_size=[16, 16], stem_channels=[8, 16], num_steps=4)
LOCALIZE = {**TINY, "keypoints_per_view": 4, "localization_weight": 1.0}


def pretrain_cfg(root, **overrides):
    base = dict(policy=LOCALIZE, suite="needle", tasks=["needle_reach"], frames_dir=str(root / "frames"),
                out_dir=str(root / "run"), episodes_per_task=4, episodes_per_shard=2, train_fraction=0.5,
                render_probability=0.3, seed=7, workers=1, steps=40, batch_size=16, lr=3e-3, warmup_steps=1,
                eval_every=20, log_every=10, threads=1)
    base.update(overrides)
    return base


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrain")
    trainer = Pretrainer(pretrain_cfg(root))
    before = trainer.validation()
    result = trainer.run()
    return root, trainer, before, result


def test_frames_are_the_episodes_observations_with_their_labels(pretrained):
    root, trainer, _, _ = pretrained
    path = frame_shard_path(root / "frames", "needle_reach", 0)
    with h5py.File(path, "r") as f:
        seeds, steps = f["episode_seed"][()], f["step"][()]
        assert f.attrs["split"] == "train" and f.attrs["task"] == "needle_reach"
        frames = {"labels": torch.from_numpy(f["labels/objects"][()]), "state": torch.from_numpy(f["state"][()]),
                  "exterior": torch.from_numpy(f["images/exterior"][()])}
    with h5py.File(frame_shard_path(root / "frames", "needle_reach", 1), "r") as f:
        assert f.attrs["split"] == "val"
    assert len(seeds) > 0
    # replay the first frame's episode with every step rendered: the frame is its observation there
    seed, step = int(seeds[0]), int(steps[0])
    env = make_env("needle_reach", privileged=True, seed=seed, image_size=(16, 16), observation="image+state")
    env.set_seed(seed)
    rollout = env.rollout(env.max_steps, make_expert(env))
    obs = rollout[step] if step == 0 else rollout["next"][step - 1]
    torch.testing.assert_close(frames["labels"][0], obs[keys.PRIVILEGED, "tracked"].float())
    torch.testing.assert_close(frames["state"][0], obs[keys.STATE].float())
    assert torch.equal(frames["exterior"][0], obs[keys.camera_key(keys.EXTERIOR)])


def test_pretraining_locates_the_objects_better_than_at_the_start(pretrained):
    root, trainer, before, result = pretrained
    for cam in keys.CAMERAS:
        assert result[f"val_localization_mm/{cam}"] < before[f"val_localization_mm/{cam}"]
        # per task: here one task, so its rows are every held-out frame
        assert result[f"val_localization_mm/needle_reach/{cam}"] == result[f"val_localization_mm/{cam}"]
    assert trainer.val_tasks == {"needle_reach": (0, trainer.val_set.shape[0])}
    assert (root / "run" / STEM).is_file() and (root / "run" / "pretrain_checkpoint.pt").is_file()


def test_a_rerun_keeps_the_shards_and_resumes(pretrained):
    root, _, _, _ = pretrained
    shard = frame_shard_path(root / "frames", "needle_reach", 0)
    stamp = shard.stat().st_mtime_ns
    done = Pretrainer(pretrain_cfg(root)).run()  # a finished run re-run: no step, its held-out errors
    assert done["step"] == 40 and "loss" not in done and done["val_localization_mm/needle_reach/exterior"] > 0
    again = Pretrainer(pretrain_cfg(root, steps=41))
    assert again.step == 40 and shard.stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match=r"rendered with other settings.*render_probability"):
        Pretrainer(pretrain_cfg(root, render_probability=0.5))
    assert (root / "frames" / MANIFEST).is_file()


def test_config_errors_name_the_value(tmp_path):
    with pytest.raises(ValueError, match="localization_weight=0"):
        Pretrainer(pretrain_cfg(tmp_path, policy={**TINY, "localization_weight": 0}))
    with pytest.raises(ValueError, match="none to train or none held out"):
        Pretrainer(pretrain_cfg(tmp_path, episodes_per_task=2))
    with pytest.raises(ValueError, match="multiple of episodes_per_shard"):
        Pretrainer(pretrain_cfg(tmp_path, episodes_per_task=5))
    with pytest.raises(ValueError, match=r"render_probability must be in \(0, 1\], got 0.0"):
        Pretrainer(pretrain_cfg(tmp_path, render_probability=0.0))
    with pytest.raises(ValueError, match=r"augment_state_noise must be >= 0 .* got -1"):
        Pretrainer(pretrain_cfg(tmp_path, augment_state_noise=-1))


def test_state_noise_reaches_the_head_in_training_only(pretrained):
    _, trainer, _, _ = pretrained
    batch = trainer.val_set[:32]
    seen = []
    hook = trainer.head.register_forward_pre_hook(lambda module, args: seen.append(args[1].clone()))
    shift = trainer.cfg["augment_shift"]
    trainer.cfg["augment_state_noise"] = 0.5
    try:
        trainer.predict(batch, augment=True)
        trainer.predict(batch, augment=False)
    finally:
        trainer.cfg["augment_state_noise"] = 0.0
        hook.remove()
    assert trainer.cfg["augment_shift"] == shift
    state = batch.get(keys.STATE).float()
    torch.testing.assert_close(seen[1], trainer.state_norm.normalize(state))  # validation reads the measured state
    std = trainer.state_norm.std
    moving = std > 1e-4  # the dims that vary over the frames
    scaled = (trainer.state_norm.unnormalize(seen[0]) - state)[:, moving] / std[moving]  # 0.5 x each dim's std
    assert moving.sum() > 10 and 0.4 < float(scaled.std()) < 0.6


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from tdhd_rl.collect import run as collect

    root = tmp_path_factory.mktemp("demos")
    collect(dict(suite="needle", tasks=["needle_reach"], episodes_per_task=2, train_fraction=0.5, out_dir=str(root),
                 image_size=[16, 16], seed=0, max_attempts=3, workers=1))
    return root


def train_cfg(data_dir, out_dir, **overrides):
    base = dict(policy=LOCALIZE, data_dir=str(data_dir), tasks=["needle_reach"], out_dir=str(out_dir), seed=0, steps=1,
                batch_size=4, warmup_steps=1, eval_every=1, ckpt_every=1, log_every=1, threads=1)
    base.update(overrides)
    return base


def test_training_starts_from_the_stem_file(pretrained, demos, tmp_path):
    root, trainer, _, _ = pretrained
    stem = root / "run" / STEM
    run = Trainer(train_cfg(demos, tmp_path / "run", init_stem=str(stem)))
    encoder = run.policy.encoder
    for name, value in trainer.stem.state_dict().items():
        torch.testing.assert_close(encoder.stem.state_dict()[name], value)
    for name, value in trainer.head.state_dict().items():  # the label statistics included
        torch.testing.assert_close(encoder.localization_head.state_dict()[name], value)
    # the EMA copy starts from it too
    torch.testing.assert_close(run.ema.encoder.stem.state_dict()["body.0.weight"], trainer.stem.state_dict()["body.0.weight"])
    run.run()
    # the pretrained stem's error on the test episodes is logged at step 0, before any training step
    rows = (tmp_path / "run" / "train" / "scalars" / "val_localization_mm" / "exterior.csv").read_text().split()
    assert [int(r.split(",")[0]) for r in rows] == [0, 1]


def test_a_stem_file_of_another_config_is_refused(pretrained, demos, tmp_path):
    root, _, _, _ = pretrained
    stem = str(root / "run" / STEM)
    with pytest.raises(ValueError, match=r"another policy config.*keypoints_per_view"):
        Trainer(train_cfg(demos, tmp_path / "a", init_stem=stem, policy={**LOCALIZE, "keypoints_per_view": 2}))
    with pytest.raises(ValueError, match="no localization head"):
        Trainer(train_cfg(demos, tmp_path / "b", init_stem=stem, policy=TINY))
    with pytest.raises(ValueError, match="both set"):
        Trainer(train_cfg(demos, tmp_path / "c", init_stem=stem, init_from=stem))
    with pytest.raises(FileNotFoundError, match="init_stem=.*does not exist"):
        Trainer(train_cfg(demos, tmp_path / "d", init_stem=str(tmp_path / "missing.pt")))


def test_load_frames_refuses_other_files(demos):
    from tdhd_rl.data.dataset import episode_files

    with pytest.raises(ValueError, match="not a frame shard"):
        load_frames(episode_files(demos, ["needle_reach"], "train"))


def test_the_other_object_frame_points_are_measured_per_view(tmp_path):
    # the tissue's right arm works relative to the cut target: its error is logged beside the lesion point's
    from tdhd_rl.modules.localization import localization_errors

    trainer = Pretrainer(pretrain_cfg(tmp_path, suite="tissue", tasks=["tissue_lift"], steps=0))
    assert trainer.layout[0][0] == "lesion_point" and trainer.frame_points == ("cut_target",)
    metrics = trainer.validation()
    batch = trainer.val_set
    cut = localization_errors(trainer.head, trainer.predict(batch), batch.get(keys.OBJECT_LABELS), trainer.layout)["cut_target"]
    for v, cam in enumerate(keys.CAMERAS):
        expected = float((cut[:, v] * 1000.0).median())
        assert metrics[f"val_localization_mm/cut_target/{cam}"] == pytest.approx(expected)
        assert metrics[f"val_localization_mm/cut_target/tissue_lift/{cam}"] == pytest.approx(expected)
        assert metrics[f"val_localization_mm/{cam}"] != metrics[f"val_localization_mm/cut_target/{cam}"]
